"""Benchmarks that print JSON: the model and planner, the simulator, the closed loop, the encoders and
the encoder-selection study. Every benchmark times compile and steady state apart."""
