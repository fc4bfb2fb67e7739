"""The maintainer tools: dataset builder, expert training, sweeps, reports, benchmarks (docs/)."""
