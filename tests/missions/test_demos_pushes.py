"""`trepang gaze demos --pushes`: the option reaches the simulator's settings and the episode's record.

Unit level: the stack's environment one episode starts with is read back by the simulator's own
settings class and turned into its runner's options, as the simulator service does at start."""

import pytest

from missions import demos
from services.simulator.service import SimulatorSettings, options_from_settings


def parse(*argv: str):
    return demos.build_parser().parse_args(["--episodes", "1", *argv])


def simulator_options(args, monkeypatch):
    for name, value in demos.stack_env(args, 3, 8123, 5799, "token", "/tmp/state").items():
        monkeypatch.setenv(name, value)
    return options_from_settings(SimulatorSettings())


def test_pushes_reach_the_simulator_at_the_rate_asked(monkeypatch):
    options = simulator_options(parse("--pushes", "--push-rate", "5"), monkeypatch)
    assert options.pushes and options.push_rate_per_min == 5.0 and options.seed == 3


def test_without_the_option_there_are_no_pushes_and_the_default_rate_is_the_simulators(monkeypatch):
    assert not simulator_options(parse(), monkeypatch).pushes
    assert demos.SIMULATOR_PUSH_RATE_PER_MIN == SimulatorSettings.model_fields["push_rate_per_min"].default
    options = simulator_options(parse("--pushes"), monkeypatch)
    assert options.pushes and options.push_rate_per_min == demos.SIMULATOR_PUSH_RATE_PER_MIN


def test_the_episode_record_says_whether_pushes_were_on():
    on = demos.EpisodeResult(0, 3, pushes=True, push_rate_per_min=demos.push_rate(parse("--pushes")))
    assert on.line().endswith("; pushes 2/min")
    assert "pushes" not in demos.EpisodeResult(0, 3).line()


@pytest.mark.parametrize("argv, reason", [(["--push-rate", "4"], "give --pushes too")])
def test_a_rate_without_pushes_is_refused_before_anything_starts(capsys, argv, reason):
    assert demos.main(["--episodes", "1", *argv]) == 2
    assert reason in capsys.readouterr().err


@pytest.mark.parametrize("rate", ["-1", "nan", "fast"])
def test_a_bad_rate_is_refused_by_the_parser(rate):
    with pytest.raises(SystemExit) as exc:
        parse("--pushes", "--push-rate", rate)
    assert exc.value.code == 2
