"""Files: atomic writes (:mod:`.atomic`), npz (:mod:`.npz`), motion.npz (:mod:`.motion`),
capture directories (:mod:`.capture`), camera files (:mod:`.camera`), scene files
(:mod:`.scene`). Formats: docs/formats.md. Plain numpy; no JAX at import.
"""
