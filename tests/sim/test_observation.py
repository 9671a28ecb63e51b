"""The observation layout: its groups tile the 48 channels, and the predicted channels are all but the inputs."""

from qwm_newton.sim.observation import OBS_GROUPS, PREDICTED_GROUPS, obs_channels, predicted_channels


def test_the_groups_tile_the_observation_and_the_predicted_channels_leave_out_the_inputs():
    assert sum(size for _, size in OBS_GROUPS) == 48 and obs_channels("action") == (36, 48)
    channels = predicted_channels()
    assert len(channels) == 48 - 3 - 12 and len(set(channels)) == len(channels)
    assert not set(channels) & set(range(*obs_channels("command"))) and not set(channels) & set(range(36, 48))
    assert set(PREDICTED_GROUPS) == {name for name, _ in OBS_GROUPS} - {"command", "action"}
