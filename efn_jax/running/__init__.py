"""The running layer: a training run, from its command line to its exported policy.

``experiment`` (the pipeline: checks, offline bank, trainer, epochs, evaluation, export), ``trainer`` (one jitted
epoch of vectorized residual SAC, Algorithm B.1), ``parallel`` (data-parallel groups), ``train_loop`` and
``chunks`` (the epochs as compiled chunks), ``rundir`` (the run directory and resume), ``offline`` (the offline
bank), ``footprint`` (memory checks before anything is allocated), ``checkpoint`` (checkpoints and the exported
policy), ``runs`` (reading run directories), ``interrupts`` (Ctrl-C), ``atomic`` (file writes) and ``cli`` (what
train.py and eval.py share).
"""
