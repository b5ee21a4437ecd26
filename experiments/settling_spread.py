"""How fragile is one episode's settling time? The paper scenario from 64 starts
perturbed by 0.1 mm and 0.01 deg around its initial pose, with integer and with
real-valued pixels; prints the spread and writes JSON.

  python experiments/settling_spread.py [--n 64] [--out results/settling_spread.json]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxservo import config as cfgmod  # noqa: E402
from jaxservo import io  # noqa: E402
from jaxservo.scenario import RunConfig, build_scenario, episodes_from, rollout_batch  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--out", default="results/settling_spread.json")
    args = ap.parse_args()
    cfg = RunConfig(compare_rules=False)
    sc = build_scenario(cfg)
    k1, k2 = jax.random.split(jax.random.key(1))
    off = jnp.asarray(cfg.initial_offset) + 1e-4 * jax.random.normal(k1, (args.n, 3))
    rot = jnp.deg2rad(jnp.asarray(cfg.initial_rotation_deg) + 0.01 * jax.random.normal(k2, (args.n, 3)))
    keys = jax.random.split(jax.random.key(0), args.n)
    rows = {}
    for rounding in (True, False):
        eps, ok = episodes_from(sc, off, rot)
        eps = eps._replace(rounding=jnp.full((args.n,), rounding))
        r = rollout_batch(sc.arm, sc.target, eps, keys, frames=cfg.frames(sc.arm), settings=cfg.settings())
        t = np.asarray(r.settling_time)
        p10, p50, p90 = np.percentile(t, [10, 50, 90])
        rows["integer" if rounding else "real"] = {
            "reached": int(ok.sum()),
            "settled": int(r.settled.sum()),
            "min_s": float(t.min()),
            "p10_s": float(p10),
            "median_s": float(p50),
            "p90_s": float(p90),
            "max_s": float(t.max()),
        }
    print(
        f"{'pixels':8s} {'settled':>8s} {'min':>6s} {'p10':>6s} {'median':>6s} {'p90':>6s} {'max':>6s}  [s]"
    )
    for name, v in rows.items():
        print(
            f"{name:8s} {v['settled']:4d}/{args.n:<3d} {v['min_s']:6.2f} {v['p10_s']:6.2f} {v['median_s']:6.2f}"
            f" {v['p90_s']:6.2f} {v['max_s']:6.2f}"
        )
    io.write_json(args.out, {"args": vars(args), "config": cfgmod.to_dict(cfg), "results": rows})
    print(f"results: {args.out}")


if __name__ == "__main__":
    main()
