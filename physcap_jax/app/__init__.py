"""End-to-end jobs on files: simulate a scene (:mod:`.simulate`), preview videos
(:mod:`.preview`), synthetic captures (:mod:`.synth`), exports (:mod:`.export`).

Submodules are imported explicitly; this file stays empty so that importing the package
costs nothing.
"""
