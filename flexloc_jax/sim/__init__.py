"""The synthetic GDTM simulator: `simulate.simulate_dataset` and its scene, motion, sensor and plotting parts."""
