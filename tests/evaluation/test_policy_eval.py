"""`trepang policy eval --episodes N`: the learned policy and the fuzzy servo closed loop, with an
out-of-view push. Short episodes; a tiny policy trained here on synthetic 512-d features."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from evaluation.policy import episodes as ep
from evaluation.policy.cli import DEFAULT_ENCODER, main as policy_eval
from evaluation.servo.episodes import EpisodeSettings
from services.policy.runner import PolicyOutput
from shared.cli import main as trepang
from tests.policy.checkpoints import pinned_checkpoint
from tests.policy.dataset_maker import make_policy_dataset

QUIET = dict(pushes=False, currents=False)   # no random pushes, still water: what the test checks is ours


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    """A gaze policy that reads 512 features, as the shipped encoder gives."""
    out = tmp_path_factory.mktemp("policy-eval")
    data = make_policy_dataset(out / "dataset", episodes=4, frames=30, test_episodes=1, features=512)
    config = out / "tiny.toml"
    config.write_text('[model]\nencoder = "gaze"\nfeature_dim = 512\nhidden = 16\nlayers = 2\n'
                      "[train]\nepochs = 1\nbatch_size = 8\n")
    assert trepang(["policy", "train", "--data", str(data), "--config", str(config), "--out", str(out / "run"),
                    "--no-progress"]) == 0
    return out / "run" / "best.pt"


class Sticks:
    """A stand-in policy that holds fixed sticks and records what it was given."""

    def __init__(self, surge=0.0, sway=0.0, heave=0.0, yaw=0.0, pump=False):
        self.axes, self.pump, self.seen = (surge, sway, heave, yaw), pump, []

    def reset(self):
        self.seen.clear()

    def observe(self, t_s, features, depth_m):
        self.seen.append((t_s, np.asarray(features).shape, depth_m))
        return PolicyOutput(*self.axes, self.pump, self.pump, 0.0, 0, 1)


class Blank:
    name = "blank"

    def encode(self, image_rgb):
        assert image_rgb.shape == (480, 640, 3)
        return type("Encoding", (), {"features": np.zeros(512, np.float32)})


def body_motion(world, start) -> tuple[float, float, float]:
    """Forward and rightward displacement (m) in the start heading, and the heading change (deg)."""
    dn, de = world.pose.north - start.north, world.pose.east - start.east
    c, s = math.cos(start.yaw), math.sin(start.yaw)
    turned = (math.degrees(world.pose.yaw - start.yaw) + 180.0) % 360.0 - 180.0
    return dn * c + de * s, -dn * s + de * c, turned


class Recorded:
    """A runner that records what it was given."""

    def __init__(self, runner):
        self.runner, self.seen = runner, []

    def reset(self):
        self.runner.reset()

    def observe(self, t_s, features, depth_m):
        self.seen.append((t_s, np.asarray(features).shape, depth_m))
        return self.runner.observe(t_s, features, depth_m)


@pytest.mark.parametrize("command, land, moved", [
    ((0.6, 0.0, 0.0, 0.0), False, "forward"), ((0.0, 0.6, 0.0, 0.0), False, "right"),
    ((0.0, 0.0, 0.0, 0.6), False, "turned"), ((0.0, 0.0, 0.0, 0.0), True, "down")])
def test_the_policys_commands_reach_the_world_on_their_axes(command, land, moved, tmp_path):
    """A checkpoint pinned to one command class: its axes must move the vehicle on the same axes."""
    from services.policy.runner import PolicyRunner

    settings = ep.EvalSettings(max_time_s=2.0, push=None, **QUIET)
    world = ep.make_world(3, settings, camera=True)
    start, depth = world.pose, world.depth_m
    runner = Recorded(PolicyRunner(pinned_checkpoint(tmp_path / "pinned.pt", command, land, feature_dim=512)))
    record = ep.run_policy_episode(3, runner, Blank(), settings, world=world)
    forward, right, turned = body_motion(world, start)
    motion = {"forward": forward > 0.4, "right": right > 0.4, "turned": turned > 20, "down": world.depth_m > depth + 0.2}
    assert [name for name, yes in motion.items() if yes] == [moved]
    assert world.pump_on is land and (record.landing_s > 1.5) is land
    # one observation per camera frame (15 Hz), on the vehicle's clock and depth
    times = [t for t, _, _ in runner.seen]
    assert len(times) == 30 and np.allclose(np.diff(times), 1 / 15)
    assert runner.seen[0][1] == (512,) and runner.seen[0][2] == pytest.approx(depth, abs=0.05)
    assert not record.success and record.sim_time_s == pytest.approx(2.0, abs=0.07)


def test_the_scripted_push_takes_the_target_out_of_view_and_the_heading_hold_brings_it_back():
    settings = ep.EvalSettings(max_time_s=5.0, push=ep.ScriptedPush(at_s=1.0), **QUIET)
    record = ep.run_policy_episode(3, Sticks(), Blank(), settings)
    assert record.pushes == 1 and record.scripted_push_s == pytest.approx(1.0, abs=0.07)
    assert record.out_of_view_pushes == 1 and record.recovered == 1
    event = record.events[0]
    assert event["scripted"] and 1.0 <= event["left_s"] <= 2.5 and event["by"] == "view"
    weak = ep.run_policy_episode(3, Sticks(), Blank(), ep.EvalSettings(
        max_time_s=3.0, push=ep.ScriptedPush(at_s=1.0, force_n=10.0, moment_nm=0.0), **QUIET))
    assert weak.pushes == 1 and weak.out_of_view_pushes == 0 and weak.events == []


@pytest.fixture
def one_thread():
    """As the command runs the encoder: two threads contend on a loaded 2-core machine."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_a_trained_policy_flies_on_the_shipped_encoders_features(tiny_policy, one_thread):
    from services.gaze_encoder.inference import GazeEncoder
    from services.policy.runner import PolicyRunner

    runner = PolicyRunner(tiny_policy)
    record = ep.run_policy_episode(5, runner, GazeEncoder(DEFAULT_ENCODER, device="cpu"),
                                   ep.EvalSettings(max_time_s=1.5, push=ep.ScriptedPush(at_s=0.5)))
    assert record.controller == "policy" and "gaze features" in record.inputs
    assert record.sim_time_s == pytest.approx(1.5, abs=0.07) and record.landing_s is not None
    assert record.pushes >= 1 and record.target_id is not None
    assert 1.5 - 1 / 15 <= runner.last_t < 1.5      # it stepped on every frame up to the limit


def test_the_fuzzy_servo_flies_the_same_start_and_push():
    settings = ep.EvalSettings(max_time_s=4.0, push=ep.ScriptedPush(at_s=1.0), **QUIET)
    record = ep.run_fuzzy_episode(3, settings)
    assert record.controller == "fuzzy" and record.inputs == "truth boxes"
    assert record.target_id == ep.make_world(3, settings, camera=False).watch.target_id
    assert record.pushes == 1 and record.scripted_push_s == pytest.approx(1.0, abs=0.1)
    assert record.out_of_view_pushes == 1
    assert EpisodeSettings().start_near is None      # servo eval keeps its random start


def test_the_watch_counts_only_pushes_that_take_the_target_out_and_times_the_return():
    def run(samples, pushes=(), recover_s=3.0):
        watch = ep.TargetWatch(7, recover_s=recover_s)
        for t, visible, *captured in samples:
            for p in pushes:
                if abs(p - t) < 1e-9:
                    watch.on_push(t, True)
            watch.observe(t, visible, bool(captured and captured[0]))
        watch.finish(samples[-1][0])
        return watch.events

    ticks = [round(0.1 * i, 1) for i in range(60)]
    out_between = lambda a, b: [(t, not a <= t < b) for t in ticks]     # noqa: E731
    [event] = run(out_between(1.2, 2.5), pushes=[1.0])
    assert (event.left_s, event.back_s, event.recovered, event.by) == (1.2, 2.5, True, "view")
    assert run(out_between(1.2, 2.5)) == []                             # gone without a push
    assert run(out_between(1.2, 1.3), pushes=[1.0]) == []               # a flicker at the edge
    assert run(out_between(4.0, 5.0), pushes=[1.0]) == []               # left long after the push
    assert run(out_between(0.5, 2.5), pushes=[1.0]) == []               # already out when pushed
    [late] = run(out_between(1.2, 5.0), pushes=[1.0])                   # back after recover_s
    assert not late.recovered and late.back_s is None and not late.censored
    [captured] = run([(t, t < 1.2, t >= 2.0) for t in ticks], pushes=[1.0])
    assert captured.recovered and captured.by == "capture"
    [cut] = run(out_between(1.2, 9.0)[:25], pushes=[1.0])               # the episode ended first
    assert not cut.recovered and cut.censored


def record(controller, seed, time_s, events=()):
    return ep.EpisodeRecord(seed=seed, controller=controller, success=time_s is not None, time_to_capture_s=time_s,
                            pushes=len(events), out_of_view_pushes=len(events),
                            recovered=sum(e["recovered"] for e in events), wall_s=1.0, sim_time_s=time_s or 60.0,
                            inputs="x", events=list(events))


def event(recovered, out_s=2.0):
    return {"push_s": 2.0, "scripted": True, "left_s": 2.2, "back_s": 2.2 + out_s if recovered else None,
            "recovered": recovered, "by": "view" if recovered else None, "censored": False}


def test_summaries_ratio_and_verdict():
    policy = [record("policy", s, t, [event(True)]) for s, t in enumerate([10.0, 12.0, 14.0, 16.0])]
    policy.append(record("policy", 4, None, [event(False)]))
    fuzzy = [record("fuzzy", s, t, [event(s % 2 == 0)]) for s, t in enumerate([6.0, 8.0, 10.0, 12.0, 14.0])]
    summaries = {"policy": ep.summarise(policy), "fuzzy": ep.summarise(fuzzy)}
    p = summaries["policy"]
    assert p["capture_rate"] == 0.8 and p["median_time_to_capture_s"] == 13.0
    assert p["out_of_view_pushes"] == 5 and p["recovery_rate"] == 0.8 and p["capture_after_push_rate"] == 0.8
    assert p["median_time_out_of_view_s"] == pytest.approx(2.0)
    assert ep.time_ratio(summaries) == pytest.approx(13.0 / 10.0)
    v = ep.verdict(summaries, 60.0)
    assert v["capture"]["met"] and v["time"]["met"] and v["recovery"]["met"] and v["met"]
    assert ep.verdict({"policy": p}, 60.0)["time"]["met"] is None      # no fuzzy servo flown
    none = {"policy": ep.summarise([record("policy", 0, None, [event(True)])]), "fuzzy": summaries["fuzzy"]}
    assert ep.verdict(none, 60.0)["time"]["met"] is False and ep.verdict(none, 60.0)["met"] is False
    assert ep.verdict(none, 30.0)["capture"]["met"] is None              # a capture may come after 30 s


def test_missing_model_is_exit_2_with_how_to_train_one(tmp_path, capsys):
    assert policy_eval(["--episodes", "1", "--model", str(tmp_path / "none.pt")]) == 2
    err = capsys.readouterr().err
    assert "no policy model" in err and "trepang policy train" in err
    with pytest.raises(SystemExit) as done:
        trepang(["policy", "eval", "--episodes", "1", "--help"])
    assert done.value.code == 0 and "out of view" in capsys.readouterr().out


def test_the_command_writes_json_a_table_and_a_plot(tiny_policy, tmp_path, capsys):
    out, png = tmp_path / "eval.json", tmp_path / "times.png"
    assert trepang(["policy", "eval", "--episodes", "1", "--seed", "3", "--max-time", "1.5", "--push-at", "0.5",
                    "--model", str(tiny_policy), "--json", str(out), "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "| policy | 1 |" in text and "| fuzzy | 1 |" in text and "verdict:" in text
    report = json.loads(out.read_text())
    assert report["fuzzy_boxes"] == "truth" and report["seeds"] == [3] and png.stat().st_size > 0
    assert set(report["summary"]) == {"policy", "fuzzy"} and "met" in report["verdict"]
    row = report["episodes"]["policy"][0]
    assert {"seed", "controller", "success", "time_to_capture_s", "pushes", "out_of_view_pushes", "recovered",
            "wall_s"} <= set(row)
    assert report["notes"] and "another encoder" in report["notes"][0]   # trained on synthetic features
