"""The linear analysis and the sampled-data step limits."""
