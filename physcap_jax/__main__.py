"""`python -m physcap_jax ...` is the `physcap` command."""

import sys

from physcap_jax.cli import main

sys.exit(main())
