"""``python -m feelwm_jax.cli``: the same as ``feelwm``."""

import sys

from feelwm_jax.cli import main

sys.exit(main())
