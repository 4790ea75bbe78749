"""MuJoCo MJX rough-terrain worlds: terrain, routes, robot, batched env, exploratory driving."""

try:  # Warp prints its banner and kernel-cache messages to stdout, which must stay clean for JSON output.
    import warp

    warp.config.quiet = True
    warp.config.log_level = warp.LOG_WARNING
except ImportError:  # impl='jax' works without Warp
    pass
