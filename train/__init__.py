"""Training scripts (the ``train`` extra): ``python -m train.ppo``, ``train.ppo_shared`` and
``train.sac`` train; ``train.evaluate`` evaluates a run or the PD baseline; ``train.report``
builds the results table. Each has a dataclass of arguments and an importable ``main(args)``."""
