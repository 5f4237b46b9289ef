"""The plumbing of `fvla_drake.train`, one concern per module.

- `errors`: `TrainingError`, the command's one error type (exit code 2).
- `rng`: the seed tree (`derive_seed`, the stream numbers) and the global RNG states.
- `ema`: the exponential moving average of the weights (what a run exports).
- `schedule`: linear warm-up + cosine decay of the learning rate.
- `batches`: the deterministic data order (`BatchPlan`), its loader and the flow-matching noise.
- `checkpoints`: the OUT/checkpoints/ layout, atomic step checkpoints, `training_state.pt`.
- `loss_log`: OUT/loss.csv and its plot.
- `interrupt`: Ctrl-C (SIGINT) and SIGTERM deferred to the end of the current step.
"""
