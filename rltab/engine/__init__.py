"""Training engines: a lean SB3 VecEnv for the python engine, and the compiled (numba) engine."""
