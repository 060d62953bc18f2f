"""The learned model: discrete SAC with a twin safety critic (see ``README.md`` in this folder).

``config`` (``TrainConfig`` and the named recipes), ``networks``, ``agent`` (the networks and their updates),
``fast_updates`` (the same updates in numpy), ``checkpoint`` (the safetensors format) and ``export`` (ONNX).
Importing this package imports nothing heavy; ``agent`` and ``networks`` import torch.
"""
