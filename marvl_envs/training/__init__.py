"""Offline code that makes and judges the models the runtime loads; the runtime never imports it.

- :mod:`marvl_envs.training.mini`: the ``mini`` backbone's data collection and training (``marvl train-backbone``).
- :mod:`marvl_envs.training.finetune`: scene-view decomposition fine-tuning and its multi-view data
  (``marvl collect``, ``marvl finetune``).
- :mod:`marvl_envs.training.evaluation`: reward fidelity of a backbone on oracle rollouts (``marvl eval-reward``).

What both sides need lives outside this package: model definitions and file formats in
``marvl_envs.encoders`` (``mini_tower``, ``image_towers``, ``resize``), camera-pose sampling in
``marvl_envs.sim.camera_poses``. ``tests/test_layering.py`` checks that gym.make, stepping and the
vector envs load nothing from here.
"""

__all__: list[str] = []  # the package's API is its submodules
