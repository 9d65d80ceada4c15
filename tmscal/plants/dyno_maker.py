"""The dyno plant's dataset maker: ``tmscal datasets make dyno`` (:func:`tmscal.plants.dyno_make.make_dyno`)."""

from __future__ import annotations

from tmscal.plants.registry import Check, DatasetMaker, MadeDataset, MakeContext, MakerOption, register_maker


def make(opts: dict, ctx: MakeContext) -> MadeDataset:
    from tmscal.plants import dyno_report
    from tmscal.plants.dyno_make import make_dyno

    ds = make_dyno(seed=opts["seed"], perturb=opts["perturb"], ideal=opts["ideal"], noise=opts["noise"], name=ctx.name,
                   jobs=ctx.jobs, scheduler=ctx.scheduler, progress=ctx.progress)
    share = dyno_report.settled_share(ds)
    ok = share >= dyno_report.SETTLED_SHARE
    return MadeDataset(ds, dyno_report.document(ds), dyno_report.metrics(ds),
                       [Check("steady_holds_settled", ok,
                              f"only {100 * share:.0f} % of the steady holds settled (needs {100 * dyno_report.SETTLED_SHARE:g} %)")])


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
    ),
    make=make,
))
