"""Runtime services: meshes and shardings, checkpoints, signals, file I/O, logs, malloc tuning, the bin/* wrapper."""
