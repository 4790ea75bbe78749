"""Closed-loop evaluation: per-episode navigation metrics, their aggregation with 95 % intervals, and the
goal-advance rule episodes use to follow a route's goals in order (see ``feelwm_jax.eval.metrics``)."""
