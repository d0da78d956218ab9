"""Speed of every layer, side by side on one device: kinematics, raw ``mjx.step``, the environment
step, and one fused training iteration (and the vmapped ablation sweep).

    python -m experiments.benchmark --only kin,env --env-batch 256          # CPU
    python -m experiments.benchmark --env-batch 4096,16384 --train-envs 4096  # GPU

Prints a table (steps per second, ratio to raw stepping, compile time, peak device memory) and
writes it as JSON (``--out``). Figures go in docs/benchmarks.md with card, date, command, commit.
Timings here are measurements for the record, never test assertions.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import time
from pathlib import Path

from omega.utils import cpu_safe_xla_flags, enable_compilation_cache

cpu_safe_xla_flags()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402


def _timeit(fn, *args, repeats: int = 5):
    """(compile+first call seconds, best steady-state seconds per call)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best


def _peak_memory_mb():
    try:
        stats = jax.devices()[0].memory_stats() or {}
        return stats.get("peak_bytes_in_use", 0) / 2**20
    except Exception:  # CPU backends may not report
        return float("nan")


def bench_kin(batches):
    from omega.kin import fk, ik, jacobian, torque_map

    rows = []
    for n in batches:
        q = jax.random.uniform(jax.random.PRNGKey(0), (n, 3), minval=-0.5, maxval=1.0)
        x = fk(q)
        qs = jnp.tile(jnp.array([0.1, -0.1, 0.42]), (n, 1))
        for name, fn, arg in (
            ("ik", jax.jit(ik), (x,)),
            ("jacobian", jax.jit(jacobian), (q,)),
            ("torque_map", jax.jit(lambda a, b, c: torque_map(a, b, c)[0]), (qs, qs * 0.1, q)),
        ):
            first, best = _timeit(fn, *arg, repeats=20)
            rows.append(
                {
                    "layer": f"kin.{name}",
                    "batch": n,
                    "compile_s": first,
                    "call_us": best * 1e6,
                    "per_sample_ns": best / n * 1e9,
                }
            )
    return rows


def _raw_stepping(env, model_of, steps: int):
    """Jitted ``(data, per_env) -> data``: ``steps`` control steps of raw ``mjx.step`` (× the env's
    substeps), each env stepping ``model_of(its slice of per_env)``."""
    from mujoco import mjx

    def run(data, per_env):
        def body(d, _):
            return jax.vmap(lambda p, dd: mjx.step(model_of(p), dd))(per_env, d), None

        return jax.lax.scan(body, data, None, length=steps * env.config.n_substeps)[0]

    return jax.jit(run)


def _env_config(impl: str, worlds: int):
    """The benchmark's EnvConfig on physics backend ``impl`` for a program of ``worlds`` envs (Warp:
    a contact buffer of WARP_CONTACTS_PER_ENV per env)."""
    from omega.physics.config import WARP_CONTACTS_PER_ENV, EnvConfig

    return EnvConfig(physics_impl=impl, warp_naconmax=WARP_CONTACTS_PER_ENV * worlds if impl == "warp" else 0)


def _tag(impl: str) -> str:
    return "" if impl == "jax" else f"[{impl}] "


def bench_env(batches, steps: int = 20, closed_chain: bool = False, no_reset: bool = False, impl: str = "jax"):
    """Raw ``mjx.step`` (× the substeps of one control step: one shared model, and each env's own
    randomized model as the env steps it, ``HopperEnv.episode_model``) and the env step at each batch size,
    for HopperEnv (the serial template) or, with ``closed_chain``, ClosedChainEnv (row 3 of the
    transfer comparison: the 3-RSR closed chain at 2 ms, 10 substeps); with ``no_reset`` also the
    env step without its auto-reset (``step_no_reset``: what the per-step reset costs). ``impl``:
    the physics backend (EnvConfig.physics_impl); rows of another than "jax" carry its name."""

    from omega.physics.env import HopperEnv

    rows = []
    for n in batches:
        if closed_chain:
            from omega.physics.closed_chain_env import ClosedChainEnv, closed_chain_config

            env, tag = ClosedChainEnv(closed_chain_config(_env_config(impl, n))), _tag(impl) + "closed chain: "
        else:
            env, tag = HopperEnv(_env_config(impl, n)), _tag(impl)
        nsub = env.config.n_substeps
        keys = jax.random.split(jax.random.PRNGKey(0), n)
        state = jax.jit(jax.vmap(env.reset))(keys)
        actions = jnp.zeros((n, 3))

        def stepping(step_fn):  # ``steps`` control steps of step_fn, vmapped over the batch
            def run(s):
                return jax.lax.scan(lambda c, _: (jax.vmap(step_fn)(c, actions), None), s, None, length=steps)[0]

            return jax.jit(run)

        shared = _raw_stepping(env, lambda _: env.mjx_model, steps)
        env_j = stepping(env.step)
        c_raw, t_raw = _timeit(shared, state.data, state.params, repeats=3)
        c_env, t_env = _timeit(env_j, state, repeats=3)
        raw_sps = n * steps / t_raw  # control steps (nsub substeps each) per second
        env_sps = n * steps / t_env
        # each env steps its own randomized model, as the env step does
        c_ep, t_ep = _timeit(_raw_stepping(env, env.episode_model, steps), state.data, state.params, repeats=3)
        rows.append(
            {
                "layer": tag + "mjx.step (x%d substeps)" % nsub,
                "batch": n,
                "compile_s": c_raw,
                "steps_per_s": raw_sps,
                "ratio": 1.0,
            }
        )
        rows.append(
            {
                "layer": tag + "mjx.step (x%d), per-env model" % nsub,
                "batch": n,
                "compile_s": c_ep,
                "steps_per_s": n * steps / t_ep,
                "ratio": (n * steps / t_ep) / raw_sps,
            }
        )
        rows.append(
            {
                "layer": tag + "env.step",
                "batch": n,
                "compile_s": c_env,
                "steps_per_s": env_sps,
                "ratio": env_sps / raw_sps,
                "peak_mem_mb": _peak_memory_mb(),
            }
        )
        if no_reset:
            c_nr, t_nr = _timeit(stepping(env.step_no_reset), state, repeats=3)  # without the auto-reset
            nr_sps = n * steps / t_nr
            rows.append(
                {
                    "layer": tag + "env.step_no_reset (no auto-reset)",
                    "batch": n,
                    "compile_s": c_nr,
                    "steps_per_s": nr_sps,
                    "ratio": nr_sps / raw_sps,
                    "peak_mem_mb": _peak_memory_mb(),
                }
            )
    return rows


def train_cfg(num_envs: int, iterations: int, spec: str = ""):
    """The benchmark's TrainConfig, with ``spec`` (comma list of NAME=VALUE on TrainConfig, e.g.
    ``ppo.num_epochs=1,network.matmul_precision=BF16_BF16_F32``) applied."""
    from experiments.common import with_train_settings
    from omega.agents.config import TrainConfig

    return with_train_settings(
        TrainConfig(num_envs=num_envs, iterations_per_chunk=iterations),
        [x for x in spec.split(",") if x.strip()],
        "--train-cfg",
    )


def _label(layer: str, spec: str) -> str:
    return f"{layer} [{spec}]" if spec else layer


def bench_rollout(num_envs: int, iterations: int, spec: str = "", impl: str = "jax"):
    """The rollout alone (env steps + encoder/actor/critic inference, no PPO update), scanned
    ``iterations`` times at fixed parameters: training minus this is the update's cost."""
    from omega.agents.rollout import make_rollout
    from omega.agents.train import make_trainer
    from omega.agents.variants import variant_array
    from omega.physics.env import HopperEnv

    env = HopperEnv(_env_config(impl, num_envs))
    cfg = train_cfg(num_envs, iterations, spec)
    trainer = make_trainer(cfg, env)
    rollout = make_rollout(env, trainer.networks, cfg)
    st = jax.jit(trainer.init)(jax.random.PRNGKey(0), variant_array("proposed"))

    def many(st):
        def body(c, k):
            es, tr = c
            es, tr, _, _ = rollout(st.params, st.obs_stats, st.variant, es, tr, k)
            return (es, tr), None

        return jax.lax.scan(body, (st.env_state, st.tracker), jax.random.split(st.rng, iterations))[0]

    first, best = _timeit(jax.jit(many), st, repeats=2)
    sps = num_envs * cfg.num_steps * iterations / best
    return [
        {
            "layer": _tag(impl) + _label("rollout only (1 run)", spec),
            "batch": num_envs,
            "compile_s": first,
            "steps_per_s": sps,
            "peak_mem_mb": _peak_memory_mb(),
        }
    ]


def bench_train(
    num_envs: int, runs: int, iterations: int, profile_dir: str | None = None, spec: str = "", impl: str = "jax"
):
    """One timed chunk of ``iterations`` fused training iterations, ``runs`` runs vmapped (1: a
    single run, traced with jax.profiler into ``profile_dir`` if given); ``spec`` as in train_cfg."""
    from omega.agents.train import make_trainer
    from omega.physics.env import HopperEnv
    from omega.studies.common import init_sweep

    if runs > 1 and jax.default_backend() == "cpu":
        print(
            f"[benchmark] skipping the {runs}-run vmapped sweep on the CPU: nested batched LAPACK inside MJX "
            f"can deadlock XLA's CPU thread pool (see experiments.common.make_sweep_chunk)",
            flush=True,
        )
        return []
    env = HopperEnv(_env_config(impl, num_envs * runs))
    cfg = train_cfg(num_envs, iterations, spec)
    trainer = make_trainer(cfg, env)
    names = (["proposed", "estimation_only", "latent_only"] * runs)[:runs]
    state = init_sweep(trainer, [(v, i) for i, v in enumerate(names)])
    chunk = jax.jit(jax.vmap(trainer.train_chunk))
    t0 = time.perf_counter()
    if profile_dir and runs == 1:  # keep the compiled program's HLO: experiments.profile_summary maps ops to source
        limit = jax.config.jax_traceback_in_locations_limit
        jax.config.update("jax_traceback_in_locations_limit", 1000)  # whole stacks (default 100 frames)
        try:
            chunk = chunk.lower(state).compile()
        finally:
            jax.config.update("jax_traceback_in_locations_limit", limit)
        os.makedirs(profile_dir, exist_ok=True)
        with open(os.path.join(profile_dir, "hlo.txt"), "w") as fh:
            fh.write(chunk.as_text())
    state, _ = chunk(state)
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, _ = chunk(state)
    jax.block_until_ready(state)
    dt = time.perf_counter() - t0
    if profile_dir and runs == 1:  # then a jax.profiler trace of one more chunk (TensorBoard / Perfetto), untimed
        # The first trace of a process is not the one kept: its op time is inflated, most of all in
        # programs of many small ops (MJX, the resets), and a small throwaway program traced first
        # does not remove it. So the chunk is traced twice and the second trace kept.
        import tempfile

        with tempfile.TemporaryDirectory() as scratch:
            with jax.profiler.trace(scratch):
                state, _ = chunk(state)
                jax.block_until_ready(state)
        with jax.profiler.trace(profile_dir, create_perfetto_trace=True):
            state, _ = chunk(state)
            jax.block_until_ready(state)
        print(
            f"[benchmark] trace and HLO in {profile_dir}: python -m experiments.profile_summary {profile_dir}",
            flush=True,
        )
    sps = runs * num_envs * cfg.num_steps * iterations / dt
    return [
        {
            "layer": _tag(impl) + _label(f"train iteration ({runs} run{'s' if runs > 1 else ''})", spec),
            "batch": num_envs * runs,
            "compile_s": compile_s,
            "steps_per_s": sps,
            "peak_mem_mb": _peak_memory_mb(),
        }
    ]


def bench_model_fields(batches, steps: int = 20):
    """Raw ``mjx.step`` (× the substeps of one control step) with one randomized model field at a
    time per env (``EPISODE_MODEL_FIELDS``) and the rest shared: which field makes the per-env
    model cost what it does."""
    from omega.physics.config import EnvConfig
    from omega.physics.env import EPISODE_MODEL_FIELDS, HopperEnv

    env = HopperEnv(EnvConfig())
    rows = []
    for n in batches:
        state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
        for name in EPISODE_MODEL_FIELDS:
            run = _raw_stepping(env, lambda v, name=name: env.mjx_model.replace(**{name: v}), steps)
            c, t = _timeit(run, state.data, getattr(state.params, name), repeats=3)
            rows.append(
                {
                    "layer": f"mjx.step (x{env.config.n_substeps}), per-env {name}",
                    "batch": n,
                    "compile_s": c,
                    "steps_per_s": n * steps / t,
                }
            )
    return rows


def backend_agreement(n: int = 256, warmup: int = 25, horizon: int = 25, impl: str = "warp"):
    """MJX's JAX backend against ``impl`` on the same states: ``n`` envs of the default EnvConfig
    are stepped ``warmup`` control steps on JAX with random actions (hopping contact, resets
    included), then both backends take the same ``horizon`` steps with the same actions from
    that state. Rows: the largest |Δqpos| and |Δqvel| over the envs after one step and after the
    horizon, and whether the contact buffer overflowed."""
    from omega.physics.env import HopperEnv, contact_overflow

    env_j = HopperEnv(_env_config("jax", n))
    env_o = HopperEnv(_env_config(impl, n))
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    acts = jax.random.uniform(jax.random.PRNGKey(2), (warmup + horizon, n, 3), minval=-1.0, maxval=1.0)

    def run(env, state, actions):
        def body(s, a):
            s = jax.vmap(env.step_no_reset)(s, a)
            return s, (s.data.qpos, s.data.qvel, contact_overflow(s.data))

        return jax.lax.scan(body, state, actions)[1]

    state = jax.jit(jax.vmap(env_j.reset))(keys)
    state = jax.jit(lambda s, a: jax.lax.scan(lambda c, x: (jax.vmap(env_j.step)(c, x), None), s, a)[0])(
        state, acts[:warmup]
    )
    data_o = jax.vmap(env_o.adopt_data)(state.data)
    qj, vj, _ = jax.jit(lambda s, a: run(env_j, s, a))(state, acts[warmup:])
    qo, vo, ov = jax.jit(lambda s, a: run(env_o, s, a))(state.replace(data=data_o), acts[warmup:])
    rows = []
    for k in (0, horizon - 1):
        rows.append(
            {
                "layer": f"[{impl}] vs jax after {k + 1} step(s)",
                "batch": n,
                "max_abs_dqpos": float(jnp.max(jnp.abs(qj[k] - qo[k]))),
                "max_abs_dqvel": float(jnp.max(jnp.abs(vj[k] - vo[k]))),
                "median_abs_dqvel": float(jnp.median(jnp.max(jnp.abs(vj[k] - vo[k]), -1))),
                "contact_overflow": bool(jnp.any(ov)),
            }
        )
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--only",
        default="kin,env,train",
        help="comma list of sections: kin, env, model_fields (raw stepping with one per-env model field at a "
        "time), closed_chain, rollout, train",
    )
    p.add_argument("--kin-batch", default="1,65536", help="kinematics batch sizes")
    p.add_argument("--env-batch", default="256", help="environment batch sizes")
    p.add_argument("--train-envs", type=int, default=256, help="environments per training run")
    p.add_argument("--sweep", type=int, default=15, help="runs in the vmapped sweep (3 variants x 5 seeds = 15)")
    p.add_argument("--train-iterations", type=int, default=2, help="iterations per timed chunk")
    p.add_argument(
        "--train-cfg",
        action="append",
        default=[],
        metavar="SPEC",
        help="extra single-run rollout/train rows with TrainConfig changed by SPEC, a comma list of NAME=VALUE "
        "(repeatable), e.g. ppo.num_epochs=1 or network.matmul_precision=BF16_BF16_F32",
    )
    p.add_argument(
        "--profile",
        default=None,
        help="write a jax.profiler trace of one single-run training chunk to this folder (and of each "
        "--train-cfg row's chunk to DIR_cfg1, DIR_cfg2, ...)",
    )
    p.add_argument(
        "--physics-impl",
        default="jax",
        help="comma list of MJX physics backends for the env, rollout and train rows (jax, warp); with warp the "
        "section 'agreement' compares the two on the same states",
    )
    p.add_argument("--out", default="runs/benchmark.json", help="JSON output path")
    a = p.parse_args(argv)
    enable_compilation_cache()
    only = set(a.only.split(","))
    unknown = only - {"kin", "env", "model_fields", "closed_chain", "rollout", "train", "agreement"}
    if unknown:
        raise SystemExit(f"--only: unknown section(s) {sorted(unknown)}")
    from omega.physics.config import PHYSICS_IMPLS, EnvConfig, validate

    impls = [x.strip() for x in a.physics_impl.split(",") if x.strip()]
    bad = [x for x in impls if x not in PHYSICS_IMPLS]
    if bad or not impls:
        raise SystemExit(f"--physics-impl: unknown backend(s) {bad}; choose from {list(PHYSICS_IMPLS)}")
    for impl in impls:
        try:
            validate(EnvConfig(physics_impl=impl))
        except ValueError as e:
            raise SystemExit(f"--physics-impl {impl}: {e}") from None
    try:
        commit = subprocess.check_output(
            ["git", "rev-parse", "--short", "HEAD"], text=True, stderr=subprocess.DEVNULL
        ).strip()
    except Exception:
        commit = "unknown"
    meta = {
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "date": time.strftime("%Y-%m-%d"),
        "commit": commit,
        "host": platform.node(),
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"# {meta}")
    print(
        f"{'layer':48s} {'batch':>7s} {'compile s':>9s} {'steps/s':>12s} {'ratio':>6s} {'call us':>10s} {'mem MB':>8s}",
        flush=True,
    )
    rows = []

    def add(new_rows):  # print each row when measured and rewrite the JSON: a cut-off run keeps what it had
        for r in new_rows:
            print(
                f"{r['layer']:48s} {r['batch']:7d} {r.get('compile_s', float('nan')):9.2f} {r.get('steps_per_s', float('nan')):12.0f} "
                f"{r.get('ratio', float('nan')):6.2f} {r.get('call_us', float('nan')):10.1f} {r.get('peak_mem_mb', float('nan')):8.0f}",
                flush=True,
            )
        rows.extend(new_rows)
        out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))

    batches = [int(b) for b in a.env_batch.split(",")]
    if "kin" in only:
        add(bench_kin([int(b) for b in a.kin_batch.split(",")]))
    if "env" in only:
        for impl in impls:
            add(bench_env(batches, no_reset=True, impl=impl))
    if "agreement" in only:
        for impl in impls:
            if impl != "jax":
                rows.extend(backend_agreement(impl=impl))
                print(json.dumps(rows[-2:]), flush=True)
                out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    raw = {
        r["batch"]: r["steps_per_s"] for r in rows if r["layer"].startswith("mjx.step") and "per-env" not in r["layer"]
    }

    def ratio(new_rows):  # each row against raw stepping at the same total batch, where measured
        for r in new_rows:
            if r["batch"] in raw:
                r["ratio"] = r["steps_per_s"] / raw[r["batch"]]
        return new_rows

    if "model_fields" in only:
        add(ratio(bench_model_fields(batches)))

    specs = [""] + list(a.train_cfg)
    if "rollout" in only:
        seen = set()
        for spec in specs:  # one row per distinct rollout: a change of PPO alone leaves it as it is
            c = train_cfg(a.train_envs, a.train_iterations, spec)
            from omega.agents.config import EstimatorConfig, PPOConfig

            what = dataclasses.replace(c, ppo=PPOConfig(), estimator=EstimatorConfig())  # what the rollout reads
            if what not in seen:
                seen.add(what)
                for impl in impls:
                    add(ratio(bench_rollout(a.train_envs, a.train_iterations, spec, impl=impl)))
    if "train" in only:
        for impl in impls:
            for runs in sorted({1, a.sweep}):
                add(ratio(bench_train(a.train_envs, runs, a.train_iterations, a.profile, impl=impl)))
        for i, spec in enumerate(a.train_cfg, 1):  # with --profile, each traced too, into DIR_cfg<i>
            add(
                ratio(
                    bench_train(a.train_envs, 1, a.train_iterations, f"{a.profile}_cfg{i}" if a.profile else None, spec)
                )
            )
    if "closed_chain" in only:
        add(bench_env(batches, closed_chain=True))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
