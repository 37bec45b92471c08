"""What uses the whole: design, identification, sweeps, the reproduction, the benchmark."""
