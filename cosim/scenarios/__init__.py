"""Named scenarios and scenario files, the vibration index, the one-loop references, figures."""
