"""Evaluation and deployment: closed-loop evaluation, export (TorchScript, ONNX), open-loop fidelity,
learning curves, ``qwm play`` in MuJoCo or Newton, and the paper's studies (``studies/``)."""
