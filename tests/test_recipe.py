"""experiments.recipe: the stage chain (each stage from the one before, its settings, its chunk), the
skip of finished stages, the budget's stop and resume, and the errors at its boundary. The
ablation calls are replaced by a stand-in that records its arguments and writes the timing line
that experiments.ablation writes (the training itself is tested in test_ablation and test_train)."""

import json
from pathlib import Path

import pytest

from experiments import ablation, recipe


def _flag(argv, name):
    """Every value that follows ``name`` in ``argv``."""
    return [argv[i + 1] for i, x in enumerate(argv) if x == name]


class FakeAblation:
    """Stands in for experiments.ablation.main: records argv and 'trains' --out to --chunks x ipc
    iterations (or, with --train-minutes below ``stop_below_min``, only half way)."""

    def __init__(self, ipc, stop_below_min=None):
        self.calls, self.ipc, self.stop_below_min = [], ipc, stop_below_min

    def __call__(self, argv):
        self.calls.append(list(argv))
        out = Path(_flag(argv, "--out")[0])
        out.mkdir(parents=True, exist_ok=True)
        if "--train-only" not in argv:  # the evaluation's file (an --eval-only call writes nothing else)
            (out / recipe.EVAL_FILE).write_text("{}")
        if "--eval-only" in argv:
            return
        target = int(_flag(argv, "--chunks")[0]) * self.ipc
        minutes = _flag(argv, "--train-minutes")
        if self.stop_below_min is not None and minutes and float(minutes[0]) < self.stop_below_min:
            target //= 2
        with open(out / recipe.TIMING_FILE, "a") as f:
            f.write(json.dumps({"train_seconds": 1.5, "iterations_after": target}) + "\n")
        (out / "policies.npz").write_bytes(b"stand-in")


def test_from_scratch_chains_four_stages(tmp_path, monkeypatch):
    fake = FakeAblation(ipc=50)
    monkeypatch.setattr(ablation, "main", fake)
    rec = recipe.main(["--out", str(tmp_path), "--variants", "proposed", "--seeds", "2", "--env", "foo=1"])
    assert [Path(_flag(c, "--out")[0]).name for c in fake.calls] == ["preset", "osc", "vmean", "fine"]
    assert [int(_flag(c, "--chunks")[0]) for c in fake.calls] == [13, 16, 21, 26]
    # the first stage from scratch with the 16-chunk preset's tracking stage (3/4 of 16 chunks: from chunk 12)
    assert _flag(fake.calls[0], "--init-from") == []
    assert _flag(fake.calls[0], "--env-from") == ["12:rewards.weights.tracking_lin_vel=6.0"]
    # each later stage from the policies of the one before
    for prev, call in zip(fake.calls, fake.calls[1:]):
        assert _flag(call, "--init-from") == [str(Path(_flag(prev, "--out")[0]) / "policies.npz")]
    osc = "rewards.weights.off_schedule_contact=-2.0"
    assert _flag(fake.calls[1], "--env") == [osc, "foo=1"] and "--single-stage" not in fake.calls[1]
    assert set(_flag(fake.calls[2], "--env")) == {osc, "critic_vel_mean=True", "rewards.weights.tracking_lin_vel=6.0",
                                                  "rewards.weights.tracking_mean_lin_vel=6.0", "foo=1"}
    assert "--widen-critic" in fake.calls[2] and "--widen-critic" not in fake.calls[3]
    assert _flag(fake.calls[3], "--train") == ["ppo.desired_kl=0.005", "ppo.max_lr=1e-3", "ppo.entropy_coef=0.003"]
    # every stage trains only but the last, which evaluates; the pass-through and sizes reach all of them
    assert ["--train-only" in c for c in fake.calls] == [True, True, True, False]
    assert all(_flag(c, "--variants") == ["proposed"] and _flag(c, "--seeds") == ["2"] for c in fake.calls)
    assert all(_flag(c, "--preset") == ["paper"] for c in fake.calls)
    assert rec["finished"] and rec["train_seconds"] == pytest.approx(4 * 1.5)
    assert json.loads((tmp_path / "recipe.json").read_text())["stages"][-1]["iterations_after"] == 1300

    # again: every stage is at its chunk, nothing is called
    fake.calls.clear()
    recipe.main(["--out", str(tmp_path)])
    assert fake.calls == []


def test_from_a_policies_file_and_resume_after_the_budget(tmp_path, monkeypatch):
    start = tmp_path / "p650.npz"
    start.write_bytes(b"stand-in")
    # a budget of 1.5 min: the first stage gets it all and stops half way (the stand-in stops below 2 min)
    fake = FakeAblation(ipc=2, stop_below_min=2.0)
    monkeypatch.setattr(ablation, "main", fake)
    out = tmp_path / "r"
    rec = recipe.main(["--out", str(out), "--from", str(start), "--iterations-per-chunk", "2", "--train-minutes", "1.5"])
    assert len(fake.calls) == 1 and Path(_flag(fake.calls[0], "--out")[0]).name == "osc"
    assert _flag(fake.calls[0], "--init-from") == [str(start)]
    assert 1.4 < float(_flag(fake.calls[0], "--train-minutes")[0]) <= 1.5
    assert not rec["finished"] and rec["stages"][0]["iterations_after"] == 16
    # the same command without the budget resumes the cut stage's folder, then runs the other two
    fake.stop_below_min = None
    rec = recipe.main(["--out", str(out), "--from", str(start), "--iterations-per-chunk", "2"])
    assert [Path(_flag(c, "--out")[0]).name for c in fake.calls[1:]] == ["osc", "vmean", "fine"]
    assert rec["finished"] and [s["iterations_after"] for s in rec["stages"]] == [32, 42, 52]
    assert rec["stages"][0]["train_seconds"] == pytest.approx(3.0)  # the cut call and the resumed one


def test_evaluates_a_last_stage_trained_with_train_only(tmp_path, monkeypatch):
    start = tmp_path / "p650.npz"
    start.write_bytes(b"stand-in")
    fake = FakeAblation(ipc=50)
    monkeypatch.setattr(ablation, "main", fake)
    recipe.main(["--out", str(tmp_path / "r"), "--from", str(start), "--train-only"])
    assert len(fake.calls) == 3 and all("--train-only" in c for c in fake.calls)
    assert not (tmp_path / "r" / "fine" / recipe.EVAL_FILE).exists()
    # without --train-only: no training, one evaluation of the last stage's folder with its settings
    fake.calls.clear()
    recipe.main(["--out", str(tmp_path / "r"), "--from", str(start)])
    assert len(fake.calls) == 1 and "--eval-only" in fake.calls[0] and "--train-only" not in fake.calls[0]
    assert Path(_flag(fake.calls[0], "--out")[0]).name == "fine"
    assert "ppo.desired_kl=0.005" in _flag(fake.calls[0], "--train")
    # and again: evaluated already, nothing to do
    fake.calls.clear()
    recipe.main(["--out", str(tmp_path / "r"), "--from", str(start)])
    assert fake.calls == []


def test_boundary_errors(tmp_path, monkeypatch):
    monkeypatch.setattr(ablation, "main", FakeAblation(ipc=50))
    with pytest.raises(SystemExit, match="no policies file"):
        recipe.main(["--out", str(tmp_path), "--from", str(tmp_path / "missing.npz")])
    with pytest.raises(SystemExit, match="must be > 0"):
        recipe.main(["--out", str(tmp_path), "--train-minutes", "0"])
