"""Study code: benchmarks, probes and the reproduction driver. The library never imports it."""
