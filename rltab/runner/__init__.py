"""The commands' wiring: config -> environment + model -> planner or learner -> terminal, run directory, Rerun."""
