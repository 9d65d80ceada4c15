"""The template on recordings it was not written for, against a plain linear output-error fit.

1. Seeded stand-ins of three kinds of user recordings (``benchmarks/own_data.py``: a two-heater
   rig at a jittered ~1 s, a building heating test at 5-minute steps with time in hours, a wall's
   heat flux at 10 s) are written as CSV logs with channel maps, ingested with ``tmscal ingest``,
   and identified with ``recipes/template-sindy.toml`` given only the dataset and
   ``split.fractions = [0.5, 0.2, 0.3]``. The peer is ``benchmarks/plain_oe.py``: a discrete
   linear output-error model fitted by scipy on the same first 70 %, free-run over the last 30 %.
2. The three shipped DaISy recordings: the template (roles only) against the shipped recipe
   written for each, on the same split.

Free-run test RMSE per channel, in the channel's unit. Run ``python benchmarks/bench_own_data.py``
(``--seeds 0 1 2`` for more stand-ins; about ten minutes per seed on 2 busy cores, most of it the
wall's latent-state fits on 13 000 samples).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import own_data  # noqa: E402
import plain_oe  # noqa: E402

from tmscal.cli.main import run  # noqa: E402
from tmscal.data import store  # noqa: E402
from tmscal.paths import shipped_recipes  # noqa: E402

SPLIT = "split.fractions=[0.5, 0.2, 0.3]"
TEMPLATE = shipped_recipes() / "template-sindy.toml"
DAISY = {"daisy-heating": "daisy-heating-sindy", "daisy-exchanger": "daisy-exchanger-sindy", "daisy-dryer": "daisy-dryer-sindy"}


JOBS = ["--jobs", "1"]


def _identify(recipe: Path, out: Path, store_dir: Path, *extra: str) -> dict:
    t0 = time.perf_counter()
    code = run(["identify", str(recipe), "--out", str(out), "--store", str(store_dir), "--quiet", *JOBS, *extra])
    name = recipe.stem
    summary = json.loads((out / name / "latest" / "summary.json").read_text())
    m = summary["metrics"]
    return {"code": code, "status": summary["status"], "rmse": m["test_sim_rmse"], "structure": m.get("structure_selected"),
            "wall_s": time.perf_counter() - t0, "warnings": [w["code"] for w in summary["warnings"]]}


def _plain(store_dir: Path, name: str, states: list[str], inputs: list[str]) -> dict:
    ds = store.load(name, store_dir)
    X, W = ds.table[states].to_numpy(), ds.table[inputs].to_numpy()
    t0 = time.perf_counter()
    rmse = plain_oe.fit_and_test(X, W, 0.7)
    return {"rmse": dict(zip(states, map(float, rmse))), "wall_s": time.perf_counter() - t0}


ROLES = {"rig": (["T1", "T2"], ["Q1", "Q2"]), "building": (["T_in"], ["P_heat", "G_sol", "T_amb"]), "wall": (["q"], ["T_i", "T_o"])}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--jobs", type=int, default=1, help="worker processes per identify run (the machine is shared)")
    ap.add_argument("--no-peer", action="store_true", help="skip the plain OE peer (its figures do not depend on tmscal; "
                    "minutes on the wall)")
    ap.add_argument("--keep", type=Path, help="write the logs, store and reports here (kept) instead of a temporary directory")
    a = ap.parse_args(argv)
    JOBS[1] = str(a.jobs)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = a.keep or Path(tmp)
        rows = []
        for seed in a.seeds:
            for kind, make in own_data.MAKERS.items():
                csv, cmap = make(tmp / f"logs-{seed}", seed)
                name = f"{kind}-{seed}"
                assert run(["ingest", str(csv), "--dataset", name, "--channels", str(cmap), "--store", str(tmp / "store"),
                            "--out", str(tmp / "reports"), "--quiet"]) == 0
                ours = _identify(TEMPLATE, tmp / "reports", tmp / "store", "--dataset", name, "--set", SPLIT)
                peer = {"rmse": {}, "wall_s": float("nan")} if a.no_peer else _plain(tmp / "store", name, *ROLES[kind])
                rows.append((name, ours, peer))
        print("\nOwn recordings: template (dataset and split only) against a plain numpy/scipy linear output-error fit")
        print(f"{'recording':<12} {'channel':<8} {'template':>10} {'plain OE':>10}  {'structure':<22} {'status':<9} {'s':>6} {'peer s':>7}")
        for name, ours, peer in rows:
            for c, v in ours["rmse"].items():
                print(f"{name:<12} {c:<8} {v:>10.4g} {peer['rmse'].get(c, float('nan')):>10.4g}  {str(ours['structure']):<22} "
                      f"{ours['status']:<9} {ours['wall_s']:>6.1f} {peer['wall_s']:>7.1f}")
        print("\nDaISy recordings: template (roles only) against the shipped recipe, both on the same split")
        print(f"{'dataset':<16} {'template':>10} {'recipe':>10} {'ratio':>7}  {'template structure':<22}")
        for ds, recipe in DAISY.items():
            ours = _identify(TEMPLATE, tmp / "reports", tmp / "store", "--dataset", ds, "--set", SPLIT)
            best = _identify(shipped_recipes() / f"{recipe}.toml", tmp / "reports", tmp / "store")
            (c, v), = ours["rmse"].items()
            b = best["rmse"][c]
            print(f"{ds:<16} {v:>10.4g} {b:>10.4g} {v / b:>7.2f}  {str(ours['structure']):<22}")
        print(f"\nload average: {' '.join(Path('/proc/loadavg').read_text().split()[:3])}")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
