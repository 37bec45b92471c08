"""The fixed-step master, its recording, the signals during a run."""
