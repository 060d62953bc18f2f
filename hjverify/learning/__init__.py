"""Learning a safety filter: the training loop and the experiment over seeds (see ``README.md`` in this folder).

``train`` (SAC proposes, the least-restrictive filter disposes), ``replay``, ``threshold`` (a threshold with a
reason, and the audit inside training), ``starts`` (exploring episodes), ``runs`` (one training run and its
evaluation), ``runstore`` (finished runs on disk) and ``experiment`` (configurations over seeds, with intervals). The model
itself (networks, updates, checkpoints) is :mod:`hjverify.agent`.
"""
