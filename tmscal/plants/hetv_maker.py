"""The tracked vehicle's dataset makers: ``tmscal datasets make hetv`` and ``tmscal datasets make hetv-bench``."""

from __future__ import annotations

from tmscal.errors import ConfigError
from tmscal.plants.registry import Check, DatasetMaker, MadeDataset, MakeContext, MakerOption, register_maker


def _ambients(text) -> list[float] | None:
    if text is None:
        return None
    if not isinstance(text, str):  # the library may pass a list
        return [float(a) for a in text]
    try:
        return [float(item) for item in text.split(",")]
    except ValueError:
        raise ConfigError(f"--ambients: {text!r} is not a list of temperatures in degC such as 25,45") from None


def check(opts: dict) -> dict:
    from tmscal.plants.hetv_make import check_options

    return {**opts, "ambients": check_options(opts["cases"], opts["perturb"], _ambients(opts["ambients"]), opts["duration"])}


def make(opts: dict, ctx: MakeContext) -> MadeDataset:
    from tmscal.plants import hetv_report
    from tmscal.plants.hetv_make import BALANCE_TOLERANCE_PCT, make_hetv

    ds = make_hetv(cases=opts["cases"], seed=opts["seed"], perturb=opts["perturb"], ambients=opts["ambients"],
                   duration_s=opts["duration"], noise=opts["noise"], jobs=ctx.jobs, progress=ctx.progress, name=ctx.name,
                   scheduler=ctx.scheduler)
    ok = hetv_report.balance_ok(ds)
    return MadeDataset(ds, hetv_report.document(ds), hetv_report.metrics(ds),
                       [Check("heat_balance", ok, "" if ok else f"a heat balance misses {BALANCE_TOLERANCE_PCT:g} %")])


def make_bench(opts: dict, ctx: MakeContext) -> MadeDataset:
    from tmscal.plants import hetv_report
    from tmscal.plants.hetv_make import make_hetv_bench

    ds = make_hetv_bench(seed=opts["seed"], perturb=opts["perturb"], points=opts["points"], noise=opts["noise"], name=ctx.name)
    return MadeDataset(ds, hetv_report.bench_document(ds), hetv_report.bench_metrics(ds))


HETV = register_maker(DatasetMaker(
    plant="hetv",
    summary="The hybrid electric tracked vehicle's TMS: open-loop excitation runs over random driving segments.",
    description="The tracked vehicle's two coolant circuits (engine and intercoolers; motors, generator, controllers, "
                "oil cooler), radiators in one air path and two fans, driven by the powertrain over random training "
                "segments of driving; fans and pumps hold random speeds for 30-300 s (no controller). The report shows "
                "the reference cycle (the seed's Figs. S6-S8, S10).",
    options=(
        MakerOption("cases", int, 8, "Number of runs.", min=1),
        MakerOption("seed", int, 0, "Seeds the plant perturbation and every run."),
        MakerOption("perturb", float, 0.0, "Scale every physical parameter (plant, engine map, vehicle) by a seeded "
                    "factor in [1-F, 1+F].", min=0.0, max=0.99),
        MakerOption("ambients", str, None, "Ambient temperatures in degC the runs cycle through (default 25,45)."),
        MakerOption("duration", int, 1800, "Length of each run, s.", min=60, max=36000),
        MakerOption("noise", float, 1.0, "Scale of the sensor noise (1: 0.2 K, 1 % of flow; 0 turns it off).", min=0.0),
    ),
    make=make,
    check=check,
))

BENCH = register_maker(DatasetMaker(
    plant="hetv-bench",
    summary="The tracked vehicle's engine bench campaign: heat rejected to coolant by five parts at steady points.",
    description="Samples the engine's heat-rejection map like the seed's Table S2: steady points of E = [T_eng, n_eng, "
                "T_out, T_env, p_env] over the stated ranges, the heat of the engine block, the three intercoolers and "
                "the oil cooler with noise of 1 % of each output's range. A dataset whose cases are the points.",
    options=(
        MakerOption("seed", int, 0, "Seeds the map perturbation, the design and the noise."),
        MakerOption("perturb", float, 0.0, "Scale every map constant by a seeded factor in [1-F, 1+F] (as `datasets make "
                    "hetv` draws them).", min=0.0, max=0.99),
        MakerOption("points", int, 1146, "Number of steady points.", min=10, max=100000),
        MakerOption("noise", float, 1.0, "Scale of the noise (1: 1 % of each output's range).", min=0.0),
    ),
    make=make_bench,
))
