"""Training scripts (the ``train`` extra): ``python -m train.ppo``, ``train.ppo_shared``,
``train.sac``, and ``train.evaluate``; each has a dataclass of arguments and an importable
``main(args)``."""
