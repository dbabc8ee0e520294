"""Training: the train state and optimizer, the jitted step, the one setup chain, backbone pretraining,
preflight checks and the trainer (`trainer.train_and_evaluate`)."""
