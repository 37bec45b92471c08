"""Building FMUs: pythonfmu and native (generated and translated C), compiling C."""
