"""The dyno plant's dataset maker: ``tmscal datasets make dyno`` (:func:`tmscal.plants.dyno_make.make_dyno`)."""

from __future__ import annotations

from tmscal.errors import ConfigError
from tmscal.plants.registry import Check, DatasetMaker, MadeDataset, MakeContext, MakerOption, register_maker


def make(opts: dict, ctx: MakeContext) -> MadeDataset:
    from tmscal.plants import dyno_report
    from tmscal.plants.dyno_make import make_dyno

    if opts.get("engine_change") is not None:  # §VI: closed-loop logs of a changed engine (tmscal.calibrate)
        from tmscal.calibrate import engine_change

        ds = engine_change.make_engine_change(opts["calibration"], opts["engine_change"], seed=opts["seed"],
                                              noise=opts["noise"], name=ctx.name,
                                              duration_s=opts.get("duration") or engine_change.DURATION_S)
        return MadeDataset(ds, engine_change.document(ds), engine_change.metrics(ds), [])

    ds = make_dyno(seed=opts["seed"], perturb=opts["perturb"], ideal=opts["ideal"], noise=opts["noise"], name=ctx.name,
                   jobs=ctx.jobs, scheduler=ctx.scheduler, progress=ctx.progress)
    share = dyno_report.settled_share(ds)
    ok = share >= dyno_report.SETTLED_SHARE
    return MadeDataset(ds, dyno_report.document(ds), dyno_report.metrics(ds),
                       [Check("steady_holds_settled", ok,
                              f"only {100 * share:.0f} % of the steady holds settled (needs {100 * dyno_report.SETTLED_SHARE:g} %)")])


def _check(opts: dict) -> dict:
    if opts.get("engine_change") is not None and not opts.get("calibration"):
        raise ConfigError("--engine-change needs --calibration (the old calibration: an engine name, a "
                          "calibration.json, a run directory or a calibrate recipe's stem)")
    if opts.get("calibration") and opts.get("engine_change") is None:
        raise ConfigError("--calibration is for --engine-change only")
    if opts.get("duration") is not None and opts.get("engine_change") is None:
        raise ConfigError("--duration is for --engine-change only")
    return opts


MAKER = register_maker(DatasetMaker(
    plant="dyno",
    summary="The engine-dyno TMS (coolant and oil loops): identification campaign (steady holds, transient "
            "segments) and a validation campaign.",
    description="The engine-dyno TMS of Vermillion, Sun and Butts (coolant and oil loops, heat exchangers, heaters, "
                "engine block), their model (1)-(13) corrected, with the rig's pipe heat loss and transport delay, "
                "mixing-valve lag and thermocouple lag (--ideal turns these off). Makes an identification campaign "
                "(steady holds over a grid of speeds and loads, transient segments at four constant heater flows) "
                "and a separate validation campaign, with thermocouple noise of 0.2 K.",
    options=(
        MakerOption("seed", int, 0, "Seeds the plant perturbation, every campaign draw and the sensor noise."),
        MakerOption("perturb", float, 0.0, "Scale every plant parameter (not the fluid properties) by a seeded factor "
                    "in [1-F, 1+F].", min=0.0, max=0.99),
        MakerOption("ideal", bool, False, "No rig effects (pipes, valve and thermocouple lags): the plant is the grey-box model."),
        MakerOption("noise", float, 1.0, "Scale of the sensor noise (1: 0.2 K and 0.5 % of flow; 0 turns it off).", min=0.0),
        MakerOption("engine_change", float, None, "Instead of the campaigns: closed-loop logs (--duration) of an engine whose "
                    "heat rejection (a1..a3) is scaled by F, under the old calibration (--calibration), with the speed and "
                    "load variation the recalibration's RLS needs (§VI; e.g. 1.3).", min=0.01),
        MakerOption("duration", int, None, "With --engine-change: seconds of logs (default 600; each of the four "
                    "speeds is held a quarter of them).", min=60),
        MakerOption("calibration", str, None, "With --engine-change: the old calibration whose controller runs the new "
                    "engine: an engine's name (its newest calibration), a calibration.json of `tmscal calibrate`, a run "
                    "directory, or a calibrate recipe's stem (its latest run under reports/)."),
    ),
    check=_check,
    make=make,
))
