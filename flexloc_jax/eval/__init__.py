"""Evaluation: the one eval step and prediction pass, metrics, the Kalman filter, restoring workdirs, and the
report writers (`evaluate.evaluate` for bin/evaluate, `evaluate.test_checkpoint` for the trainer)."""
