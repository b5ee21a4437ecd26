"""Background worker of tests/test_tune.py (the ``tune-*`` jobs of
tests/_jobs.py, so its compiles use the second core while other modules run).

  python -m tests._tune_job arm OUT.json   the arm's reverse-mode gradient against
                                           central finite differences (float64)
  python -m tests._tune_job f32 OUT.json   the camera's gradient in float32
                                           (x64 off, as users run it)
  python -m tests._tune_job fwd OUT.json   the camera's gradient in forward mode
                                           (jax.jacfwd, float64)
"""

import dataclasses
import json
import sys

from jaxservo.runtime import configure_jax
from tests._jobs import MIN_COMPILE_TIME_S

MODE, OUT = sys.argv[1], sys.argv[2]
configure_jax("float32" if MODE == "f32" else "float64", min_compile_time_s=MIN_COMPILE_TIME_S)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

from jaxservo import config  # noqa: E402
from jaxservo.tune import TuneConfig, batch_terms, initial_params, loss_and_grad  # noqa: E402
from jaxservo.tune_runner import setup  # noqa: E402
from tests._tune_configs import ARM, CAMERA, with_fixed_poses  # noqa: E402


def main() -> None:
    if MODE == "arm":
        cfg = config.from_dict(TuneConfig, ARM)
    elif MODE == "fwd":
        cfg = dataclasses.replace(config.from_dict(TuneConfig, CAMERA), gradient="forward")
    else:
        cfg = config.from_dict(TuneConfig, CAMERA)
        cfg = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, dtype="float32"))
    sc, batch, _ = setup(cfg)
    if MODE == "f32":
        batch = with_fixed_poses(sc, batch)
    dtype = sc.arm.q_min.dtype
    th = jnp.asarray(initial_params(cfg), dtype)
    ev = jax.jit(lambda th: loss_and_grad(cfg, sc, th, batch))(th)
    res = {
        "dtype": str(dtype),
        "x64": bool(jax.config.jax_enable_x64),
        "loss": float(ev.loss),
        "grad": np.asarray(ev.grad, np.float64).tolist(),
        "grads": np.asarray(ev.grads, np.float64).tolist(),
        "losses": np.asarray(ev.terms.loss, np.float64).tolist(),
        "used": np.asarray(ev.used).tolist(),
    }
    if MODE == "arm":
        f = jax.jit(lambda th: jnp.mean(batch_terms(cfg, sc, th, batch).loss))
        h = 1e-5
        fd = [float((f(th.at[i].add(h)) - f(th.at[i].add(-h))) / (2 * h)) for i in range(th.shape[0])]
        res["fd"] = fd
    with open(OUT, "w") as fh:
        json.dump(res, fh)


if __name__ == "__main__":
    main()
