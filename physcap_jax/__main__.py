"""`python -m physcap_jax ...` is the `physcap` command."""

import sys

from physcap_jax.cli.main import main

sys.exit(main())
