"""The BEV plant's dataset maker: ``tmscal datasets make bev`` (:func:`tmscal.plants.make.make_bev`)."""

from __future__ import annotations

from tmscal.errors import ConfigError
from tmscal.plants.registry import Check, DatasetMaker, MadeDataset, MakeContext, MakerOption, register_maker


def parse_ambients(text: str | None) -> list[float] | None:
    """``"10,45"`` -> ``[10.0, 45.0]``; None stays None (the plant's default climates)."""
    if text is None:
        return None
    values = []
    for item in text.split(","):
        try:
            values.append(float(item))
        except ValueError:
            raise ConfigError(f"--ambients: {item.strip()!r} is not a temperature in degC; expected a list such as 10,45") from None
    return values


def check(opts: dict) -> dict:
    from tmscal.plants.make import check_options

    ambients = opts["ambients"]
    if ambients is not None and not isinstance(ambients, str):  # the library may pass a list
        ambients = ",".join(str(a) for a in ambients)
    return {**opts, "ambients": check_options(opts["cases"], opts["perturb"], parse_ambients(ambients))}


def make(opts: dict, ctx: MakeContext) -> MadeDataset:
    from tmscal.plants import make_report
    from tmscal.plants.make import make_bev

    ds = make_bev(cases=opts["cases"], seed=opts["seed"], perturb=opts["perturb"], ambients=opts["ambients"],
                  jobs=ctx.jobs, progress=ctx.progress, name=ctx.name, noise=opts["noise"], jitter=opts["jitter"],
                  scheduler=ctx.scheduler)
    ok = make_report.balance_ok(ds)
    return MadeDataset(ds, make_report.document(ds), make_report.metrics(ds),
                       [Check("heat_balance", ok, "" if ok else f"a heat balance misses {make_report.BALANCE_TOLERANCE_PCT:g} %")])


MAKER = register_maker(DatasetMaker(
    plant="bev",
    summary="The BEV TMS plant over the WLTC: designed cases of 1800 s per configuration and ambient.",
    options=(
        MakerOption("cases", int, 48, "Number of cases (1800 s each); 700 is thesis scale.", min=1),
        MakerOption("seed", int, 0, "Seeds the plant perturbation and every case."),
        MakerOption("perturb", float, 0.0, "Scale every physical parameter by a seeded factor in [1-F, 1+F].", min=0.0, max=0.99),
        MakerOption("ambients", str, None, "Ambient temperatures in degC, e.g. 10,45 (default 35,-15: hot and cold)."),
        MakerOption("noise", float, 1.0, "Scale of the sensor noise (0 turns it off).", min=0.0),
        MakerOption("jitter", float, 1.0, "Scale of the simulator ripple (0 turns it off).", min=0.0),
    ),
    make=make,
    check=check,
))
