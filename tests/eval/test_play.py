"""``qwm play``: the committed Go1 walker, exported to TorchScript and ONNX, walks sim-to-sim in MuJoCo's C engine on
Go1's published MJCF and in the project's Newton scene, driven by the exported file; the videos have the frames and
size asked for; bad input is one line and exit code 2.

The bounds are physical: a robot standing still under the 0.5 m/s command scores a velocity error of 0.5 m/s, so
< 0.25 m/s means it covers at least half the commanded speed (measured on this CPU: MuJoCo 0.16 m/s with the MJCF's
passive joint damping and friction, 0.13 m/s without them, Newton 0.15 m/s; docs/evaluation.md, "qwm play"); the
base stays between 0.25 m and 0.36 m (Go1's touchdown height is 0.325 m, a fall is below 0.16 m).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import FIXTURES
from qwm_cli import invoke_qwm

from qwm_newton.eval.export import export_policy

WALKER = FIXTURES / "ppo_go1_walker.safetensors"
SECONDS = 4.0
STANDING_ERROR = 0.5  # |v_xy - cmd| of a robot that does not move, under the 0.5 m/s command
HEIGHT_BAND = (0.25, 0.36)


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict[str, Path]:
    """The walker exported once per format."""
    out = tmp_path_factory.mktemp("play")
    return {"pt": export_policy(WALKER, out / "walker.pt"), "onnx": export_policy(WALKER, out / "walker.onnx")}


@pytest.fixture(scope="module")
def go1_xml(robots_dir) -> Path:
    """Go1's published MJCF (mujoco_menagerie's, meshes stripped; ../shared/robots)."""
    return robots_dir / "go1.xml"


def _play(*args) -> dict:
    result = invoke_qwm(["play", *map(str, args), "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.output)


def _assert_walks(run: dict, steps: int) -> dict:
    (segment,) = run["segments"]
    assert run["falls"] == 0 and segment["falls"] == 0, run
    assert segment["steps"] == steps
    assert HEIGHT_BAND[0] < segment["mean_base_height"] < HEIGHT_BAND[1], segment
    vx, vy, _ = segment["mean_velocity"]
    assert vx > 0.25 and abs(vy) < 0.1, segment
    assert segment["velocity_error"] < STANDING_ERROR / 2, segment
    assert segment["yaw_rate_error"] < 0.15, segment
    return segment


@pytest.mark.parametrize("fmt", ["pt", "onnx"])
def test_the_walker_walks_in_mujoco_on_go1s_published_description(fmt, exported, go1_xml):
    run = _play(exported[fmt], "--robot", "go1", "--description", go1_xml, "--engine", "mujoco",
                "--command", "0.5,0,0", "--seconds", SECONDS)["runs"][0]
    assert run["engine"] == "mujoco" and run["algo"] == "specialist" and run["control_dt"] == pytest.approx(0.02)
    kept = _assert_walks(run, int(SECONDS / 0.02))
    # the MJCF lists its legs FR, FL, RR, RL; the policy's order is FL, FR, RL, RR
    assert run["joint_map"]["FL_hip_abduction"] == "FL_hip_joint" and run["joint_map"]["RR_knee"] == "RR_calf_joint"
    assert list(run["joint_map"])[:3] == ["FL_hip_abduction", "FL_hip_flexion", "FL_knee"]
    assert any("actuators disabled" in n for n in run["notes"]) and any("passive joint damping" in n for n in run["notes"])
    if fmt == "pt":
        # the MJCF's passive joint damping (1-2 N m s/rad, beside the PD's 1) and friction loss slow the gait: without
        # them the walker is faster, closer to the 0.5 m/s it was trained on in the Newton scene, which has neither
        off = _play(exported[fmt], "--robot", "go1", "--description", go1_xml, "--passive", "off",
                    "--seconds", SECONDS)["runs"][0]
        free = _assert_walks(off, int(SECONDS / 0.02))
        assert free["mean_velocity"][0] > kept["mean_velocity"][0] + 0.05
        assert free["velocity_error"] < kept["velocity_error"]


def test_the_same_file_walks_in_the_newton_scene_and_is_filmed_with_mujoco(exported, go1_xml, tmp_path):
    from PIL import Image

    gif = tmp_path / "gait.gif"
    seconds = 3.0
    run = _play(exported["onnx"], "--robot", "go1", "--engine", "newton", "--seconds", seconds, "--description", go1_xml,
                "--video", gif, "--fps", 5, "--width", 160, "--height", 120)["runs"][0]
    assert run["engine"] == "newton" and run["video"] == str(gif)
    _assert_walks(run, int(seconds / 0.02))
    assert not [n for n in run["notes"] if "differ" in n], run["notes"]  # the scene simulates the exported PD
    with Image.open(gif) as image:
        assert image.n_frames == int(seconds * 5) and image.size == (160, 120)
        image.seek(image.n_frames - 1)
        last = np.asarray(image.convert("RGB"))
    assert last.std() > 10  # a rendered scene, not a blank frame
    assert not list(tmp_path.glob(".*.tmp*"))


def test_mujoco_observes_a_newton_state_exactly_as_the_env_does(exported, go1_xml):
    """The env's state after 40 walking steps, copied into MuJoCo's Go1 (joints through the name map, Newton's
    COM-referenced base velocity converted to MuJoCo's body-origin one): play's observation equals the env's."""
    import mujoco
    import torch

    from qwm_newton.eval.mujoco_robot import load_description
    from qwm_newton.eval.play import ExportedPolicy, _newton_env, build_observation, command_schedule, robot_control

    policy = ExportedPolicy(exported["pt"])
    ctrl = robot_control(policy.meta, "go1")
    env = _newton_env("go1", ctrl, policy.meta, 2.0)
    command = command_schedule("0.5,0.1,0.3", None, 1.0)[0].command
    for _ in range(40):
        env.set_commands(np.array([command], np.float32))
        action = policy(env.obs_clean_t[0].numpy(), ctrl.mu)
        env.step(torch.as_tensor(action, dtype=torch.float32)[None])
    env.set_commands(np.array([command], np.float32))
    expected = env.obs_clean_t[0].numpy().copy()
    q, qd = env.scene.state_0.joint_q.numpy()[:19], env.scene.state_0.joint_qd.numpy()[:18]
    robot = load_description(go1_xml, physics_dt=ctrl.physics_dt, source_joint_names=ctrl.source_joint_names)
    quat = np.array([q[6], q[3], q[4], q[5]])  # Newton x y z w -> MuJoCo w x y z
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, quat)
    rot = rot.reshape(3, 3)
    com = robot.model.body_ipos[robot.base_body]
    origin_velocity = qd[:3] - np.cross(qd[3:6], rot @ com)
    robot.set_state(q[:3], quat, q[7:], base_lin_vel_w=origin_velocity, base_ang_vel_b=rot.T @ qd[3:6], joint_vel=qd[6:])
    s = robot.proprioception()
    observed = build_observation(s["lin_vel_b"], s["ang_vel_b"], s["gravity_b"], command, s["joint_pos"] - ctrl.default_pos,
                                 s["joint_vel"], action)
    assert np.abs(expected[:12]).max() > 0.05  # a moving robot, not the rest state
    np.testing.assert_allclose(observed, expected, atol=2e-5)


def test_a_command_schedule_and_an_mp4_in_mujoco(exported, go1_xml, tmp_path):
    import imageio.v2 as imageio

    schedule = tmp_path / "commands.json"
    schedule.write_text(json.dumps([{"start": 0, "vx": 0.5, "vy": 0, "yaw": 0}, {"start": 1.0, "vx": 0.0, "vy": 0.0, "yaw": 0.0}]))
    mp4 = tmp_path / "gait.mp4"
    run = _play(exported["pt"], "--robot", "go1", "--description", go1_xml, "--commands", schedule, "--seconds", 2.0,
                "--video", mp4, "--fps", 10, "--width", 160, "--height", 96)["runs"][0]
    walk, stand = run["segments"]
    assert (walk["start"], walk["end"], walk["steps"]) == (0.0, 1.0, 50) and walk["command"] == [0.5, 0.0, 0.0]
    assert (stand["start"], stand["end"], stand["steps"]) == (1.0, 2.0, 50) and stand["command"] == [0.0, 0.0, 0.0]
    assert run["falls"] == 0 and stand["mean_velocity"][0] < walk["mean_velocity"][0]
    reader = imageio.get_reader(str(mp4))
    try:
        assert reader.count_frames() == 20 and tuple(reader.get_meta_data()["size"]) == (160, 96)
        assert reader.get_meta_data()["fps"] == pytest.approx(10.0)
    finally:
        reader.close()


def test_command_files_csv_and_json(tmp_path):
    from qwm_newton.eval.play import Segment, command_schedule, load_commands

    csv_file = tmp_path / "c.csv"
    csv_file.write_text("start,vx,vy,yaw\n0,0.5,0,0\n2.5,0,0.3,-0.4\n")
    json_file = tmp_path / "c.json"
    json_file.write_text(json.dumps({"segments": [{"start": 0, "vx": 0.5, "vy": 0, "yaw": 0}, {"start": 2.5, "vx": 0, "vy": 0.3, "yaw": -0.4}]}))
    expected = [Segment(0.0, 0.5, 0.0, 0.0), Segment(2.5, 0.0, 0.3, -0.4)]
    assert load_commands(csv_file) == expected and load_commands(json_file) == expected
    assert command_schedule(None, None, 3.0) == [Segment(0.0, 0.5, 0.0, 0.0)]
    assert command_schedule(" -0.2, 0.1 ,0.5", None, 3.0) == [Segment(0.0, -0.2, 0.1, 0.5)]


def _retagged_torchscript(source: Path, out: Path, edit) -> Path:
    """A copy of an exported TorchScript file with its qwm.json changed by ``edit(meta)``."""
    import torch

    extra = {"qwm.json": ""}
    module = torch.jit.load(str(source), _extra_files=extra)
    meta = json.loads(extra["qwm.json"])
    edit(meta)
    torch.jit.save(module, str(out), _extra_files={"qwm.json": json.dumps(meta)})
    return out


def test_a_policy_that_walks_in_newton_and_falls_in_mujoco_shows_in_the_report(exported, go1_xml, tmp_path):
    """The walker with its exported stiffness zeroed: MuJoCo applies the file's PD law and Go1 collapses (falls,
    restarts, collapses again); the Newton scene drives its stage's PD and walks. The table says both, and says
    that the engines disagree and that the scene's gains differ from the file's."""

    def limp(meta):
        meta["control"]["go1"]["stiffness"] = [0.0] * 12

    policy = _retagged_torchscript(exported["pt"], tmp_path / "limp.pt", limp)
    result = invoke_qwm(["play", str(policy), "--robot", "go1", "--description", str(go1_xml),
                         "--engine", "both", "--seconds", "2"])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "in mujoco, 2 s" in text and "in newton, 2 s" in text
    falls = int(text.split("mujoco: ")[1].split(" fall")[0])
    assert falls >= 1 and "newton: no fall in 2 s" in text
    assert f"the engines disagree: falls mujoco {falls}, newton 0" in text
    assert "the exported stiffness differs from the Newton scene's" in text


def _bad_inputs(exported: dict[str, Path], go1_xml: Path, tmp: Path) -> list[tuple[list, str]]:
    (tmp / "broken.xml").write_text("<mujoco><worldbody><body></mujoco>")
    (tmp / "two_joints.xml").write_text(
        '<mujoco><worldbody><body name="b" pos="0 0 1"><freejoint/><geom size="0.1"/>'
        '<body name="l"><joint name="j1"/><geom size="0.05"/><body name="m"><joint name="j2"/><geom size="0.05"/>'
        "</body></body></body></worldbody></mujoco>"
    )
    (tmp / "late.csv").write_text("start,vx,vy,yaw\n0,0.5,0,0\n9,0,0,0\n")
    (tmp / "nostart.json").write_text('[{"vx": 0.5, "vy": 0, "yaw": 0}]')
    (tmp / "bad.json").write_text("[{")

    def eleven_joints(meta):
        meta["control"]["go1"]["default_joint_pos"] = meta["control"]["go1"]["default_joint_pos"][:11]

    short = _retagged_torchscript(exported["pt"], tmp / "short.pt", eleven_joints)
    pt, xml = str(exported["pt"]), str(go1_xml)
    base = [pt, "--robot", "go1", "--description", xml, "--seconds", "1"]
    return [
        ([pt, "--robot", "spot", "--description", xml], "has no control facts for robot 'spot' (it has: go1)"),
        ([str(short), "--robot", "go1", "--description", xml], "default_joint_pos has 11 joints; play drives 12"),
        ([pt, "--robot", "go1", "--description", str(tmp / "missing.xml")], "missing.xml: description not found"),
        ([pt, "--robot", "go1", "--description", str(tmp / "broken.xml")], "broken.xml: cannot read the description"),
        ([pt, "--robot", "go1", "--description", str(tmp / "two_joints.xml")], "has 2 hinge joints; the policy drives 12"),
        ([pt, "--robot", "go1", "--description", str(WALKER)], "not a robot description (expected .xml, .mjcf, .urdf)"),
        ([pt, "--robot", "go1"], "--engine mujoco needs --description PATH"),
        ([pt, "--robot", "go1", "--engine", "newton", "--video", str(tmp / "v.mp4")], "--video needs --description PATH"),
        ([*base, "--engine", "bullet"], "unknown engine 'bullet' (choose mujoco, newton, or both)"),
        ([*base, "--command", "0.5,0"], "--command '0.5,0': expected three numbers vx,vy,yaw"),
        ([*base, "--command", "fast,0,0"], "'fast' is not a number"),
        ([*base, "--commands", str(tmp / "late.csv")], "a segment starts at 9 s, not before the run ends (--seconds 1)"),
        ([*base, "--commands", str(tmp / "nostart.json")], "segment 1: missing start"),
        ([*base, "--commands", str(tmp / "bad.json")], "bad.json: not valid JSON"),
        ([*base, "--commands", str(tmp / "c.txt")], "command file not found"),
        ([*base, "--command", "0,0,0", "--commands", str(tmp / "late.csv")], "give --command or --commands, not both"),
        ([*base, "--video", str(tmp / "v.avi")], "--video must end in .mp4 or .gif (got '.avi')"),
        ([*base, "--video", str(tmp / "v.mp4"), "--width", "161"], "--width/--height must be even numbers"),
        ([*base, "--seconds", "0"], "--seconds must be positive"),
        ([*base, "--passive", "some"], "unknown --passive 'some' (choose keep or off)"),
        ([str(WALKER), "--robot", "go1", "--description", xml], "not an exported policy (expected .pt or .onnx"),
    ]


def test_bad_input_is_one_line_and_exit_code_2(exported, go1_xml, tmp_path):
    for args, message in _bad_inputs(exported, go1_xml, tmp_path):
        result = invoke_qwm(["play", *args])
        assert result.exit_code == 2, (args, result.output)
        assert message in result.output and "Traceback" not in result.output, (args, result.output)
        assert len(result.output.strip().splitlines()) == 1, (args, result.output)
    assert not list(tmp_path.glob("v.*")) and not list(tmp_path.glob(".v*"))


def test_play_reads_each_robot_s_gait_shape_and_rebuilds_it_for_older_exports(exported):
    import copy

    from qwm_newton.eval.play import ExportedPolicy, robot_control

    meta = ExportedPolicy(exported["pt"]).meta
    assert np.allclose(robot_control(meta, "go1").gait_shape, 1.0)  # Go1 is the generator's reference
    # an export from before the gait shape: the same rule on the metadata's action scale and default pose; a robot
    # with Spot's action unit (0.025 rad) and the ANYmals' forward-pointing hind knees gets 2.5 and negated hind knees
    old = copy.deepcopy(meta)
    entry = old["control"]["go1"]
    del entry["gait_shape"]
    entry["action_scale"] = 0.025
    entry["default_joint_pos"] = [0.0, 0.4, -0.8, 0.0, 0.4, -0.8, 0.0, -0.4, 0.8, 0.0, -0.4, 0.8]
    shape = robot_control(old, "go1").gait_shape
    assert np.allclose(np.abs(shape), 2.5) and shape[[2, 5, 8, 11]].tolist() == [2.5, 2.5, -2.5, -2.5]
