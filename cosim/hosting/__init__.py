"""Components: cores, signals and FMUs (through fmpy), the C helper, the native loop."""
