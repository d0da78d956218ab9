"""Host-side driver: train chunk by chunk, checkpoint after each, resume, log progress.

Works with a single TrainState or a batched one (leading run axis from ``jax.vmap``): the
metrics of ``train_chunk`` then have shape (runs, iterations_per_chunk) and every JSONL row
carries its run index.
"""

from __future__ import annotations

import json
import math
import os
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import jax
import numpy as np

from omega.agents import checkpoint as ckpt
from omega.runs import RunFolderError, run_lock

METRICS_FILE = "metrics.jsonl"
PROGRESS_FILE = "eval_progress.jsonl"  # the periodic evaluation's rows (``progress_eval``), one per run and chunk


class TrainingDiverged(RuntimeError):
    """Raised when a chunk produced non-finite losses or parameters.

    Attributes: iteration (first bad iteration, 1-based), run (run index or None),
    last_good_step (latest checkpoint step that passes its checksums, or None).
    """

    def __init__(self, message: str, iteration: int, run: Optional[int], last_good_step: Optional[int]):
        super().__init__(message)
        self.iteration, self.run, self.last_good_step = iteration, run, last_good_step


def _to_py(x: Any):
    x = np.asarray(x)
    if x.dtype == bool:
        return bool(x)
    if np.issubdtype(x.dtype, np.integer):
        return int(x)
    v = float(x)
    return None if not math.isfinite(v) else v


def metric_rows(metrics: Dict[str, np.ndarray], chunk: int) -> List[Dict[str, Any]]:
    """Per-iteration (and per-run, if batched) JSON-ready rows; NaN/inf -> None."""
    it = np.asarray(metrics["iteration"])
    batched = it.ndim == 2
    runs = it.shape[0] if batched else 1
    rows = []
    for r in range(runs):
        for i in range(it.shape[-1]):
            row: Dict[str, Any] = {"chunk": chunk}
            if batched:
                row["run"] = r
            for k, v in metrics.items():
                v = np.asarray(v)
                row[k] = _to_py(v[r, i] if batched else v[i])
            rows.append(row)
    return rows


def _weighted(values: np.ndarray, weights: np.ndarray) -> float:
    w = np.where(np.isfinite(values), weights, 0.0)
    return float(np.sum(np.nan_to_num(values) * w) / np.sum(w)) if np.sum(w) > 0 else float("nan")


def summarize_chunk(metrics: Dict[str, np.ndarray]) -> Dict[str, float]:
    """Chunk summary over iterations (and runs): episode statistics weighted by the number of
    finished episodes, counts summed, iteration/env_steps the maximum, the rest averaged."""
    n = np.asarray(metrics["episodes_finished"], np.float64)
    out = {}
    for k, v in metrics.items():
        v = np.asarray(v, np.float64)
        if k in ("episode_return", "episode_length", "survival_rate"):
            out[k] = _weighted(v, n)
        elif k in ("iteration", "env_steps"):
            out[k] = float(np.max(v))
        elif k in ("nonfinite_count", "episodes_finished"):
            out[k] = float(np.sum(v))
        else:
            out[k] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
    return out


def format_duration(seconds: float) -> str:
    """``"42s"``, ``"3m12s"`` or ``"2h05m"`` for a duration [s] (rounded to whole seconds)."""
    t = max(int(round(seconds)), 0)
    if t < 60:
        return f"{t}s"
    if t < 3600:
        return f"{t // 60}m{t % 60:02d}s"
    return f"{t // 3600}h{t % 3600 // 60:02d}m"


def chunk_time_estimate(chunk_times: Sequence[float]) -> float:
    """Expected time of one more chunk [s]: the mean of this call's chunk times without the
    first (which includes the compile) when there are later ones."""
    times = list(chunk_times)[1:] if len(chunk_times) > 1 else list(chunk_times)
    return float(np.mean(times)) if times else float("nan")


def format_progress(
    chunk: int,
    num_chunks: int,
    summary: Dict[str, float],
    steps_per_s: float,
    runs: Optional[int],
    *,
    elapsed_s: Optional[float] = None,
    eta_s: Optional[float] = None,
) -> str:
    """One progress line; with ``elapsed_s`` it ends in ``| 3m12s elapsed, ETA 7m40s`` (the ETA:
    time left [s] to the end of the run, omitted if None)."""
    s = summary
    head = f"[{runs} runs, mean] " if runs else ""
    return (
        f"{head}chunk {chunk + 1}/{num_chunks} | it {int(s['iteration'])} | "
        f"steps {int(s['env_steps'])} | {steps_per_s:,.0f} steps/s | "
        f"return {s['episode_return']:.3f} | ep len {s['episode_length']:.1f} | "
        f"survival {s['survival_rate']:.2f} | "
        + (f"level {s['curriculum_level']:.2f} | " if "curriculum_level" in s else "")
        + f"reward {s['mean_reward']:.4f} | "
        f"pol {s['loss/policy']:.4f} val {s['loss/value']:.4f} ent {s['loss/entropy']:.3f} "
        f"vel {s['loss/velocity']:.4f} con {s['loss/contact']:.4f} "
        f"rec {s['loss/reconstruction']:.4f} kl_z {s['loss/kl_latent']:.3f} "
        + (f"sym {s['loss/symmetry']:.4f} " if s.get("loss/symmetry", 0.0) else "")
        + "| "
        f"kl {s['approx_kl']:.4f} lr {s['learning_rate']:.2e} | "
        f"nonfinite {int(s['nonfinite_count'])}"
        + (
            ""
            if elapsed_s is None
            else f" | {format_duration(elapsed_s)} elapsed"
            + ("" if eta_s is None or not math.isfinite(eta_s) else f", ETA {format_duration(eta_s)}")
        )
    )


def _tensorboard_writer(out_dir: str, enabled: bool):
    if not enabled:
        return None
    try:
        from tensorboardX import SummaryWriter  # optional dependency
    except Exception:  # pragma: no cover - optional
        return None
    return SummaryWriter(os.path.join(out_dir, "tensorboard"))


def _truncate_metrics(path: str, keep_below_chunk: int, print_fn: Callable[[str], None] = print) -> None:
    """Drop rows of chunks that have no checkpoint (written before an interruption). A last line
    that is not valid JSON (cut off by a kill between buffered writes) is dropped with a notice;
    an invalid line elsewhere raises :class:`omega.runs.RunFolderError` naming it."""
    if not os.path.exists(path):
        return
    try:
        with open(path) as f:
            lines = [(n, line) for n, line in enumerate(f, 1) if line.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise RunFolderError(f"cannot read {path}: {getattr(e, 'strerror', None) or e}") from None
    kept, changed = [], False
    for i, (n, line) in enumerate(lines):
        try:
            row = json.loads(line)
            if not isinstance(row, dict):
                raise ValueError("not a JSON object")
        except ValueError as e:
            if i == len(lines) - 1:
                print_fn(f"{path}: dropped the cut-off last line {n} (not valid JSON)")
                changed = True
                continue
            raise RunFolderError(f"{path}: line {n} is not a valid metrics row ({str(e).splitlines()[0]})") from None
        if row.get("chunk", -1) < keep_below_chunk:
            kept.append(line if line.endswith("\n") else line + "\n")
            changed |= not line.endswith("\n")
        else:
            changed = True
    if changed:
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.writelines(kept)
        os.replace(tmp, path)


def run_training(
    train_chunk_fn: Callable[[Any], Tuple[Any, Dict[str, Any]]],
    init_state: Any,
    num_chunks: int,
    out_dir: str,
    *,
    max_to_keep: Optional[int] = 3,
    tensorboard: bool = True,
    print_fn: Callable[[str], None] = print,
    time_budget_s: Optional[float] = None,
    start_chunk: int = 0,
    eta_end_chunk: Optional[int] = None,
    clock_start: Optional[float] = None,
    progress_eval: Optional[Callable[[Any], Dict[str, Any]]] = None,
    progress_every: int = 1,
) -> Tuple[Any, Dict]:
    """Train ``num_chunks`` chunks with checkpointing and resumption.

    Args:
      train_chunk_fn: (jitted) ``state -> (state, metrics)``, e.g. ``jax.jit(trainer.train_chunk)``
        or ``jax.jit(jax.vmap(trainer.train_chunk))``.
      init_state: the initial state; also the restore target (structure/shapes/dtypes).
      num_chunks: total chunks of the run (a resumed run continues to this number).
      out_dir: run directory: ``checkpoints/``, ``metrics.jsonl``, ``tensorboard/``.
      max_to_keep: checkpoints kept (None: all).
      tensorboard: write TensorBoard scalars if tensorboardX is importable.
      print_fn: where the one-line-per-chunk progress goes.
      time_budget_s: wall-clock budget of this call [s], compile included. After each chunk the
        loop stops early (checkpoint saved, a line printed) if one more chunk as long as the
        fastest so far would overrun it; a later call with the same ``out_dir`` resumes. None: no budget.
      start_chunk: chunks of the run that ``init_state`` has already trained (a run continued from a
        saved policy at iteration ``start_chunk`` × iterations per chunk): with no checkpoint in
        ``out_dir``, training starts at this chunk, not at 0. A checkpoint, where there is one, wins.
      eta_end_chunk: the chunk the progress lines' ETA counts to (default ``num_chunks``;
        :func:`run_stages` passes the run's last chunk).
      clock_start: ``time.perf_counter()`` value the progress lines' elapsed time counts from
        (default: the start of this call).
      progress_eval: ``state -> {name: value per run}``, a cheap evaluation run after every
        ``progress_every``-th chunk and after the last; its rows (chunk, run, iteration and the
        values) go to ``eval_progress.jsonl`` and TensorBoard (``eval/<name>``), one line printed.

    Returns:
      (final state, host metrics of the last chunk run; {} if nothing was left to run).

    ``out_dir`` is locked for the call (:func:`omega.runs.run_lock`). A latest checkpoint that
    fails its checksums or cannot be read is skipped for the one before it (one line printed) and
    moved to ``checkpoints/set_aside/``; the metrics rows of the chunks after it are dropped.

    Raises:
      TrainingDiverged: a chunk produced non-finite losses/parameters. Its state is not saved;
        the last good checkpoint stays the latest.
      omega.agents.checkpoint.CheckpointMismatch (a ValueError): the checkpoint doesn't fit
        ``init_state`` (the folder was trained with other settings).
      omega.agents.checkpoint.CheckpointCorrupt (a ValueError): no checkpoint is usable.
      omega.runs.RunFolderLocked: another process writes to ``out_dir``.
      omega.runs.RunFolderError: ``metrics.jsonl`` has an invalid line before its last.
    """
    if not 0 <= start_chunk <= num_chunks:
        raise ValueError(f"start_chunk must be in [0, num_chunks={num_chunks}], got {start_chunk}")
    with run_lock(out_dir, print_fn=print_fn):
        return _run_training(
            train_chunk_fn,
            init_state,
            num_chunks,
            out_dir,
            max_to_keep=max_to_keep,
            tensorboard=tensorboard,
            print_fn=print_fn,
            time_budget_s=time_budget_s,
            start_chunk=start_chunk,
            eta_end_chunk=eta_end_chunk,
            clock_start=clock_start,
            progress_eval=progress_eval,
            progress_every=progress_every,
        )


def _run_training(
    train_chunk_fn,
    init_state,
    num_chunks,
    out_dir,
    *,
    max_to_keep,
    tensorboard,
    print_fn,
    time_budget_s,
    start_chunk,
    eta_end_chunk,
    clock_start,
    progress_eval,
    progress_every,
):
    manager = ckpt.make_manager(os.path.join(out_dir, ckpt.CHECKPOINT_SUBDIR), max_to_keep)
    metrics_path = os.path.join(out_dir, METRICS_FILE)
    state, start = init_state, start_chunk
    t_call = time.perf_counter()
    t_clock = t_call if clock_start is None else clock_start
    end_chunk = num_chunks if eta_end_chunk is None else eta_end_chunk
    last: Dict[str, Any] = {}
    fastest = float("inf")  # the fastest chunk so far: the first one includes the compile
    chunk_times: List[float] = []
    writer = None
    try:
        restored = ckpt.restore_latest(manager, init_state, print_fn=print_fn)
        if restored is not None:
            start, state, meta = restored
            ckpt.set_aside(manager, start, print_fn=print_fn)  # skipped newer steps: their numbers are saved again
            print_fn(f"resumed from checkpoint {start} (iteration {meta.get('iteration')}) in {out_dir}")
            if start > num_chunks:
                print_fn(f"checkpoint {start} is past this run's {num_chunks} chunks: nothing to train")
        _truncate_metrics(metrics_path, start, print_fn)
        _truncate_metrics(os.path.join(out_dir, PROGRESS_FILE), start, print_fn)
        writer = _tensorboard_writer(out_dir, tensorboard)
        for chunk in range(start, num_chunks):
            t0 = time.perf_counter()
            new_state, metrics = train_chunk_fn(state)
            metrics = jax.device_get(metrics)
            jax.block_until_ready(new_state)
            elapsed = time.perf_counter() - t0
            metrics = {k: np.asarray(v) for k, v in metrics.items()}
            batched = metrics["iteration"].ndim == 2
            finite = np.asarray(metrics["finite"], bool)
            if not finite.all():
                bad = np.argwhere(~finite)[0]
                run = int(bad[0]) if batched else None
                it = int(metrics["iteration"][tuple(bad)])
                good = ckpt.latest_good_step(manager)
                msg = (
                    f"non-finite loss or parameters at iteration {it}"
                    f"{f' (run {run})' if batched else ''} in chunk {chunk + 1}; stopping. "
                    f"Last good checkpoint: "
                    f"{'none' if good is None else os.path.join(str(manager.directory), str(good))}"
                )
                print_fn(msg)
                raise TrainingDiverged(msg, it, run, good)
            rows = metric_rows(metrics, chunk)
            with open(metrics_path, "a") as f:
                for row in rows:
                    f.write(json.dumps(row) + "\n")
            if writer is not None:
                for row in rows:
                    prefix = f"run_{row['run']}/" if batched else ""
                    for k, v in row.items():
                        if (
                            k not in ("chunk", "run", "iteration")
                            and isinstance(v, (int, float))
                            and not isinstance(v, bool)
                        ):
                            writer.add_scalar(prefix + k, v, row["iteration"])
                writer.flush()
            env_steps = metrics["env_steps"]
            per_iter = env_steps[..., 0] / np.maximum(metrics["iteration"][..., 0], 1)
            steps = float(np.sum(env_steps[..., -1] - env_steps[..., 0] + per_iter))
            summary = summarize_chunk(metrics)
            ckpt.save_checkpoint(
                manager,
                chunk + 1,
                new_state,
                {
                    "chunk": chunk + 1,
                    "iteration": int(np.max(metrics["iteration"])),
                    "runs": int(metrics["iteration"].shape[0]) if batched else None,
                },
            )
            now = time.perf_counter()
            chunk_times.append(now - t0)  # training, logging and the save
            eta = max(end_chunk - (chunk + 1), 0) * chunk_time_estimate(chunk_times)
            print_fn(
                format_progress(
                    chunk,
                    num_chunks,
                    summary,
                    steps / max(elapsed, 1e-9),
                    metrics["iteration"].shape[0] if batched else None,
                    elapsed_s=now - t_clock,
                    eta_s=eta,
                )
            )
            state, last = new_state, metrics
            if progress_eval is not None and ((chunk + 1) % max(progress_every, 1) == 0 or chunk + 1 == num_chunks):
                _progress(progress_eval, new_state, chunk, metrics["iteration"], out_dir, writer, print_fn)
            spent = time.perf_counter() - t_call
            fastest = min(fastest, elapsed)
            if time_budget_s is not None and chunk + 1 < num_chunks and spent + fastest > time_budget_s:
                print_fn(
                    f"time budget {time_budget_s:.0f} s reached after chunk {chunk + 1}/{num_chunks} "
                    f"({spent:.0f} s spent); stopping, the same out_dir resumes"
                )
                break
    finally:
        if writer is not None:
            writer.close()
        manager.close()
    return state, last


def _progress(progress_eval, state, chunk: int, iteration, out_dir: str, writer, print_fn) -> None:
    """One periodic evaluation: rows to PROGRESS_FILE and TensorBoard, a line with the run means."""
    values = {k: np.atleast_1d(np.asarray(v, np.float64)) for k, v in progress_eval(state).items()}
    its = np.atleast_1d(np.asarray(iteration)[..., -1])
    rows = [
        {"chunk": chunk, "run": r, "iteration": int(its[r]), **{k: _to_py(v[r]) for k, v in values.items()}}
        for r in range(len(its))
    ]
    with open(os.path.join(out_dir, PROGRESS_FILE), "a") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")
    if writer is not None:
        for row in rows:
            for k, v in row.items():
                if k not in ("chunk", "run", "iteration") and v is not None:
                    writer.add_scalar(f"run_{row['run']}/eval/{k}", v, row["iteration"])
        writer.flush()
    means = ", ".join(f"{k} {np.nanmean(v):.3f}" for k, v in values.items())
    print_fn(f"  eval at it {int(np.max(its))} (mean of {len(its)} run{'s' if len(its) > 1 else ''}): {means}")


def run_stages(
    stages: Sequence[Tuple[int, Callable[[Any], Tuple[Any, Dict[str, Any]]]]],
    init_state: Any,
    num_chunks: int,
    out_dir: str,
    *,
    time_budget_s: Optional[float] = None,
    print_fn: Callable[[str], None] = print,
    start_chunk: int = 0,
    **kwargs,
) -> Tuple[Any, Dict]:
    """:func:`run_training` in stages: ``stages`` is ``[(first_chunk, train_chunk_fn), ...]``
    with first_chunk 0 for the first stage and increasing; stage i trains chunks
    ``first_chunk_i .. first_chunk_{i+1} - 1`` with its own chunk function (e.g. another reward),
    all into one ``out_dir`` (one checkpoint series, one metrics file). Resuming picks the stage
    of the latest checkpoint. The time budget covers all stages; when it stops a stage early, the
    later stages are not started. ``start_chunk`` (a run continued from a saved policy, see
    :func:`run_training`) counts as chunks done where ``out_dir`` has no checkpoint: the stages
    before it are skipped, and the stage it falls in trains from it. Other keyword arguments go
    to :func:`run_training`."""
    if not 0 <= start_chunk <= num_chunks:
        raise ValueError(f"start_chunk must be in [0, num_chunks={num_chunks}], got {start_chunk}")
    starts = [s for s, _ in stages]
    if not starts or starts[0] != 0 or any(b <= a for a, b in zip(starts, starts[1:])):
        raise ValueError(f"stage starts must begin at 0 and increase, got {starts}")

    def chunks_done() -> int:
        manager = ckpt.make_manager(os.path.join(out_dir, ckpt.CHECKPOINT_SUBDIR), writable=False)
        step = ckpt.latest_good_step(manager)
        manager.close()
        return start_chunk if step is None else step

    bounds = [
        (s, min(starts[i + 1] if i + 1 < len(stages) else num_chunks, num_chunks), fn)
        for i, (s, fn) in enumerate(stages)
    ]
    bounds = [b for b in bounds if b[0] < b[1]]  # stages that start before the run's end
    t0 = time.perf_counter()
    state, last, done = init_state, {}, chunks_done()
    for i, (start, end, fn) in enumerate(bounds):
        if done >= end and i + 1 < len(bounds):  # finished in an earlier call (the last one restores the state)
            continue
        left = None if time_budget_s is None else time_budget_s - (time.perf_counter() - t0)
        if i > 0 and left is not None and left <= 0:  # like run_training, a call trains at least one chunk
            break
        if len(bounds) > 1 and max(start, done) < end:
            print_fn(f"stage {i + 1}/{len(bounds)}: chunks {max(start, done) + 1}..{end}")
        state, m = run_training(
            fn,
            state,
            end,
            out_dir,
            time_budget_s=left,
            print_fn=print_fn,
            start_chunk=min(start_chunk, end),
            eta_end_chunk=num_chunks,
            clock_start=t0,
            **kwargs,
        )
        last = m or last
        done = chunks_done()
        if done < end:  # stopped by the budget inside this stage
            break
    return state, last
