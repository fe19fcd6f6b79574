"""The Table-1 protocol's bookkeeping (``agra_jax.demo.table1``) with its heavy steps replaced by fakes: every piece
lands as a JSON, a rerun skips finished pieces (and only those), a DIR of another protocol is refused, every joint
run starts from the one stage-1 checkpoint in slices ending at the CKA points; and the summary statistics."""

from __future__ import annotations

import json
import math
import os

import pytest

from agra_jax.demo import table1, table1_report

P = table1.SMOKE


def _fakes(monkeypatch, calls: list):
    def prepare_data(config_path, workdir, p):
        calls.append(("data",))
        return {"train": f"{workdir}/data/toyworld_id", "diag": f"{workdir}/data/toyworld_diag"}

    def train_slice(config_path, workdir, variant, run, overrides, stop_after):
        calls.append(("train", run, stop_after, overrides.get("init.checkpoint"), overrides["train.stage"]))
        return {"run": run, "step": stop_after}

    def measure_cka(checkpoint, stage1, diag, p):
        calls.append(("cka", checkpoint))
        return {"layer": 2, "cka_all_tokens": 0.9 if "/runs/agra" in checkpoint else 0.7, "cka_observed_frame": 0.8}

    def measure_diagnostics(checkpoint, diag, out, p, which):
        calls.append((which, checkpoint))
        run = checkpoint.split("/runs/")[1].split("/")[0]  # <arm>_s<seed> or stage1
        seed = int(run.rsplit("_s", 1)[1]) if "_s" in run else 0
        bonus = 0.1 if run.startswith("agra") else 0.0
        share = {"instructed_object_words": [0.1 + bonus] * 8, "chance": 0.05}
        return {
            "attention": {
                "summary": {
                    "in_mask_ratio": {"mean_over_blocks": 0.3 + bonus + 0.01 * seed},
                    "chance_ratio": {"mean_over_blocks": 0.1},
                    "centroid_error": {"mean_over_blocks": 1.0 - bonus},
                }
            },
            "intervene": {"matched_sensitivity_ratio": {k: {"R": 2.0 + bonus} for k in table1.KINDS}},
            "text_attention": {"summary": {"in_instructed_object_mask": share}},
        }[which]

    def measure_closed_loop(checkpoint, out, p):
        calls.append(("closed_loop", checkpoint))
        return {"splits": {s: {"success": 0.5} for s in table1_report.SPLITS}}

    for fn in (prepare_data, train_slice, measure_cka, measure_diagnostics, measure_closed_loop):
        monkeypatch.setattr(table1, fn.__name__, fn)


def test_resume_skips_finished_pieces(monkeypatch, tmp_path):
    calls: list = []
    _fakes(monkeypatch, calls)
    summary = table1.run_protocol(str(tmp_path), P)
    runs = [f"{arm}_s{seed}" for seed in P.seeds for arm in table1_report.ARMS]  # seed-major
    stage1 = os.path.join(str(tmp_path), "runs", "stage1", "checkpoints", str(P.stage1_steps))
    trains = [c for c in calls if c[0] == "train"]
    assert trains[0] == ("train", "stage1", P.stage1_steps, None, "video_only")
    assert trains[1:] == [("train", r, s, stage1, "joint") for r in runs for s in P.cka_points]  # one stage 1 for all
    assert sorted(c[1] for c in calls if c[0] == "closed_loop") == sorted(table1.step_dir(str(tmp_path), r, P.steps)
                                                                           for r in runs)  # fmt: skip
    pieces = tmp_path / "pieces"
    assert (pieces / "stage1" / "text_attention.json").exists() and (pieces / "wam_s1" / "cka_2.json").exists()
    assert all(json.loads(f.read_text()).get("piece_seconds") is not None for f in pieces.rglob("*.json"))
    table = (tmp_path / "table1.md").read_text()
    assert "10.31 vs 8.41" in table and "2.82 vs 1.95" in table and "1.01 vs 0.99" in table and "10.19 vs 8.36" in table
    assert summary["verdicts"]["msr_mean"] == "paper's direction" and summary["verdicts"]["ce"] == "paper's direction"

    calls.clear()
    table1.run_protocol(str(tmp_path), P)
    assert calls == []  # everything finished: nothing recomputed
    (pieces / "wam_s1" / "cka_2.json").unlink()
    (pieces / "agra_l8_s0" / "closed_loop.json").unlink()
    table1.run_protocol(str(tmp_path), P)
    assert calls == [("closed_loop", table1.step_dir(str(tmp_path), "agra_l8_s0", P.steps)),
                     ("cka", table1.step_dir(str(tmp_path), "wam_s1", 2))]  # fmt: skip


def test_a_dir_of_another_protocol_is_refused(monkeypatch, tmp_path):
    _fakes(monkeypatch, [])
    table1.run_protocol(str(tmp_path), P)
    with pytest.raises(SystemExit, match="protocol"):
        table1.run_protocol(str(tmp_path), table1.FULL)


def test_an_interrupted_piece_leaves_no_file(tmp_path):
    pieces = table1.Pieces(str(tmp_path))

    def boom():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        pieces.get("a/b", boom)
    assert not pieces.done("a/b") and pieces.get("a/b", lambda: {"x": 1})["x"] == 1
    assert pieces.get("a/b", boom)["x"] == 1  # done: not recomputed


def test_a_slice_already_trained_is_not_retrained(monkeypatch, tmp_path):
    """A killed protocol whose slice checkpointed before its JSON was written: the rerun records it, trains nothing."""
    run = tmp_path / "runs" / "wam_s0"
    (run / "checkpoints" / "2").mkdir(parents=True)
    (run / "metrics.jsonl").write_text(json.dumps({"step": 2, "loss": 0.5}) + "\n")
    monkeypatch.setattr(table1, "train", lambda *a: pytest.fail("retrained a finished slice"))
    rec = table1.train_slice("configs/demo.py", str(tmp_path), "wam", "wam_s0", {"train.seed": 0}, 2)
    assert rec["metrics"]["loss"] == 0.5 and "--config.train.stop_after=2" in rec["command"]
    assert os.path.islink(run / "data") and os.path.islink(run / "stats.json")


def test_mean_standard_error_and_verdict():
    s = table1_report.stats([1.0, 2.0, 3.0])
    assert s["mean"] == 2.0 and s["se"] == pytest.approx(1.0 / math.sqrt(3)) and s["n"] == 3
    hi, lo = {"mean": 1.0, "se": 0.1}, {"mean": 0.5, "se": 0.1}
    assert table1_report.verdict(hi, lo, +1) == "paper's direction"  # 0.5 > 2 x 0.141
    assert table1_report.verdict(hi, lo, -1) == "opposite direction"
    near = {"mean": 0.6, "se": 0.1}
    assert table1_report.verdict(near, lo, +1) == "paper's direction, within noise"
    assert table1_report.verdict(lo, near, +1) == "opposite, within noise"


def test_partial_report_over_the_seeds_finished_in_every_arm(monkeypatch, tmp_path):
    """``--report`` on an interrupted protocol: a table over the seeds every arm has finished, marked partial."""
    _fakes(monkeypatch, [])
    table1.run_protocol(str(tmp_path), P)
    (tmp_path / "pieces" / "freeze_backbone_s1" / "closed_loop.json").unlink()  # seed 1 unfinished in one arm
    assert table1_report.finished_seeds(str(tmp_path / "pieces"), P) == [0]
    table1.main([f"--workdir={tmp_path}", "--smoke", "--report"])
    summary = json.loads((tmp_path / "summary_partial.json").read_text())
    assert summary["seeds"] == [0] and summary["arms"]["wam"]["aim"]["n"] == 1
    assert set(summary["verdicts"].values()) == {"one seed: no standard error"}
    text = (tmp_path / "table1_partial.md").read_text()
    assert text.startswith("**Partial**: seeds 0 of 0, 1 are finished in every arm")
    for f in (tmp_path / "pieces" / "wam_s0").glob("*.json"):
        f.unlink()
    with pytest.raises(ValueError, match="no training seed is finished"):
        table1.main([f"--workdir={tmp_path}", "--smoke", "--report"])
