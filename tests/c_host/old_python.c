/*
 * A stand-in for the library of a Python too old for the pythonfmu FMUs (3.9), for
 * tests/test_c_host.py: a host preloads it (LD_PRELOAD), and the FMU's entry library must
 * refuse it at fmi2Instantiate, naming the version found and the one needed, before
 * pythonfmu's library (which would need the whole C API) is loaded.
 */

const char *Py_GetVersion(void) { return "3.9.18 (a stand-in: tests/c_host/old_python.c)"; }

int Py_IsInitialized(void) { return 0; }
