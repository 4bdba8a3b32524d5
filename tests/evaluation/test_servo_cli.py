"""`trepang servo ...` as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import REPO


def trepang(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "shared.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def test_eval_writes_a_report_that_says_which_boxes_were_used(tmp_path):
    out = tmp_path / "eval.json"
    run = trepang("servo", "eval", "--episodes", "1", "--seed", "8", "--truth-detections", "--controllers",
                  "fixed,proportional", "--json", str(out))
    assert run.returncode == 0, run.stderr
    assert "detections: ground-truth boxes" in run.stdout and "| fixed | 1 |" in run.stdout
    report = json.loads(out.read_text())
    assert report["detections"] == "truth" and report["seeds"] == [8]
    assert set(report["summary"]) == {"fixed", "proportional"}
    assert report["episodes"]["fixed"][0]["detections"] == "truth"


def test_eval_with_a_missing_rule_set_is_a_clear_error(tmp_path):
    run = trepang("servo", "eval", "--episodes", "1", "--truth-detections", "--rules", str(tmp_path / "nope.json"))
    assert run.returncode == 2 and "does not exist" in run.stderr


def test_eval_refuses_impossible_captures_and_altitudes():
    run = trepang("servo", "eval", "--episodes", "1", "--truth-detections", "--captures", "0")
    assert run.returncode == 2 and "--captures must be at least 1" in run.stderr
    run = trepang("servo", "eval", "--episodes", "1", "--truth-detections", "--start-altitude", "-2")
    assert run.returncode == 2 and "--start-altitude" in run.stderr


def test_help_explains_the_commands():
    run = trepang("servo", "tune", "--help", timeout=60)
    assert run.returncode == 0 and "PSO" in run.stdout and "--population" in run.stdout


def test_tune_writes_a_loadable_rule_set(tmp_path):
    from services.fuzzy_servo.rules import RuleSet

    out = tmp_path / "rules.json"
    run = trepang("servo", "tune", "--out", str(out), "--population", "2", "--iterations", "1",
                  "--episodes-per-particle", "1", "--q-episodes", "1", "--seed", "1008", "--max-time", "30")
    assert run.returncode == 0, run.stderr
    rules = RuleSet.load(out)
    assert rules.name == "learned" and rules.build().n_rules == 25
    assert {"fitness_fixed", "fitness_pso", "kept", "training_seeds"} <= set(rules.provenance)
    assert json.loads(run.stdout[: run.stdout.rindex("}") + 1])["population"] == 2
