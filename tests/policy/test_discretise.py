"""Paper 000 Fig. 4: per-axis 5-cluster GMM, the 625-class table."""

import numpy as np
import pytest

from services.policy.discretise import AXES, CommandClasses


def scripted_commands(rng, n=600):
    surge = rng.choice([0.0, 0.3, 0.5, -0.3, 0.4], n) + rng.normal(0, 0.01, n)
    sway = np.zeros(n)                                   # the scripted pilot never sways
    heave = rng.choice([0.0, -0.4], n, p=[0.8, 0.2]) + rng.normal(0, 0.01, n)
    yaw = rng.choice([0.0, 0.2, -0.2, 0.35, -0.35], n) + rng.normal(0, 0.01, n)
    return np.stack([surge, sway, heave, yaw], 1)


def test_a_command_goes_to_a_class_and_back_to_its_clusters_command():
    rng = np.random.default_rng(0)
    commands = scripted_commands(rng)
    classes = CommandClasses.fit(commands)
    assert classes.count == 5 ** 4 == 625
    idx = classes.encode(commands)
    assert idx.min() >= 0 and idx.max() < 625
    back = classes.decode(idx)
    # each axis comes back within its cluster: the means of the five well separated values
    assert np.abs(back - commands).max() < 0.06
    # a cluster's command stays in a cluster of that value (an axis of two values splits each
    # between several of its five components, a few thousandths apart)
    np.testing.assert_allclose(classes.decode(classes.encode(back)), back, atol=0.01)
    np.testing.assert_array_equal(classes.join(classes.split(idx)), idx)
    for axis in classes.axes:
        assert np.all(np.diff(axis.means) >= 0)                        # class k: the k-th lowest command


def test_the_table_survives_a_round_trip_through_plain_numbers(tmp_path):
    classes = CommandClasses.fit(scripted_commands(np.random.default_rng(1)))
    again = CommandClasses.from_dict(classes.to_dict())
    x = scripted_commands(np.random.default_rng(2), 50)
    np.testing.assert_array_equal(again.encode(x), classes.encode(x))
    table = again.table()
    assert len(table) == 625 and set(table[0]) == {"class", *AXES}
    with pytest.raises(ValueError):
        CommandClasses.from_dict({**classes.to_dict(), "axes": ["yaw", "sway", "heave", "surge"]})


def test_too_few_commands_or_the_wrong_shape_is_refused():
    with pytest.raises(ValueError, match="record more"):
        CommandClasses.fit(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="N x 4"):
        CommandClasses.fit(np.zeros((30, 3)))


def test_the_fig4_plot_is_drawn(tmp_path):
    from services.policy.discretise import plot_clusters

    commands = scripted_commands(np.random.default_rng(3))
    plot_clusters(commands, CommandClasses.fit(commands), tmp_path / "clusters.png")
    assert (tmp_path / "clusters.png").stat().st_size > 10_000
