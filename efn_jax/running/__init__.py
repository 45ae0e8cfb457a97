"""The running layer: a training run, from its command line to its exported policy.

``experiment`` (the pipeline over the stages below), ``rundir`` (the run directory, its config.json, metrics.jsonl
and resume), ``offline`` (the offline bank: its origin, reuse and collection) and ``footprint`` (memory checks
before anything is allocated), ``calibration`` (what a run measures on its bank before it trains), ``build`` (the
trainer, its compiled epoch and the loop over them), ``train_loop`` and ``chunks`` (the epochs as compiled chunks),
``logs`` (start lines and TensorBoard), ``interrupts`` (Ctrl-C), ``finish`` (the final evaluation and the
export); ``trainer`` (one jitted epoch of vectorized residual SAC, Algorithm B.1) and ``parallel`` (data-parallel
groups), ``checkpoint`` (checkpoints and the exported policy), ``runs`` (reading run directories), ``atomic``
(file writes) and ``cli`` (what train.py and eval.py share).
"""
