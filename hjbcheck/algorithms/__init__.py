"""The algorithms: VIP, its baselines, their shared parts and the registry.

- `registry`: every name ``--algo`` accepts, with its class and config (ALGORITHMS);
- `protocol`: what the trainer, the run file, the audit and studies ask of an algorithm;
- `base`: the set-up, acting and value gradient the algorithms share;
- `config`, `exploration`: the checks and mixins of the algorithms' config dataclasses, and the
  exploration schedule they all share;
- `hjb`: the HJB kernels (V, grad V, the instantaneous advantage, the residual);
- `networks`: the networks (value, dynamics and reward models, mlp) and the task's exact model;
- `vip/`: VIP (config, losses, agent); `baselines/`: the comparison methods.

Each algorithm's module docstring links its page under docs/algorithms/.
"""
