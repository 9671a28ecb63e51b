"""The package's public surface: a light import and lazily resolved names."""

from __future__ import annotations

import subprocess
import sys


def _fresh_python(code: str, absent: tuple[str, ...], then: str = "") -> str:
    """Run ``code`` in a new interpreter, check that none of the ``absent`` top-level packages got
    imported by it, run ``then``, and return what was printed."""
    check = f"\nimport sys\nheavy = [m for m in {absent!r} if m in sys.modules]\nassert not heavy, heavy\n"
    out = subprocess.run([sys.executable, "-c", code + check + then], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_import_is_light_and_names_resolve_lazily():
    then = (
        "assert qwm_newton.EnvConfig().num_envs == 8\n"
        "assert callable(qwm_newton.compute_mu_raw) and callable(qwm_newton.export_policy)\n"
        "try:\n    qwm_newton.nothing_here\nexcept AttributeError:\n    print('ok')\n"
    )
    assert _fresh_python("import qwm_newton", ("torch", "warp", "pxr", "newton"), then).endswith("ok")


def test_the_ppo_package_is_light():
    """``qwm_newton/cli/train.py`` reads ``qwm_newton.learning.ppo.ALGOS`` at import time; the trainer and policy load on use."""
    code = "import qwm_newton.learning.ppo\nfrom qwm_newton.learning.ppo import ALGOS, PRESETS, PPOConfig\nprint(','.join(ALGOS))\n"
    then = "assert callable(qwm_newton.learning.ppo.train_ppo) and callable(qwm_newton.learning.ppo.load_ppo_policy)\n"
    assert _fresh_python(code, ("torch", "rsl_rl", "warp", "newton", "pxr"), then) == "ppo,pme-ppo,specialist,bot-ppo"


def test_every_lazy_name_exists():
    import qwm_newton

    for name in qwm_newton._LAZY:
        assert getattr(qwm_newton, name) is not None, name


def test_the_world_model_update_needs_no_simulator_packages():
    """The agent, its config, the reward tables its tracking terms read and the scene's timing import without Warp,
    Newton or USD, so ``bench/wm_throughput.py --synthetic-replay`` runs on a GPU machine that has only PyTorch."""
    code = (
        "from qwm_newton.sim.scene import SceneConfig\n"
        "from qwm_newton.learning.qwm_trainer import world_model_config, QWMTrainConfig\n"
        "from qwm_newton.learning.world_model.agent import QWMAgent\n"
        "from qwm_newton.learning.world_model.tracking import TrackingTerms\n"
        "cfg = world_model_config(QWMTrainConfig(preset='debug'), 7, SceneConfig().control_dt)\n"
        "assert cfg.behavior.reward_source == 'decoded_tracking'\n"
        "QWMAgent(cfg, device='cpu', tracking=TrackingTerms.of(('go1', 'spot'), SceneConfig().control_dt))\n"
        "print(round(SceneConfig().control_dt, 6))\n"
    )
    assert _fresh_python(code, ("warp", "pxr", "newton", "mujoco", "mujoco_warp")) == "0.02"
