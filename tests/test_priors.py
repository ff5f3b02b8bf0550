"""The pose spaces bundled with the package (physcap_jax/mocap/priors, thesis 5.4.1.2): they
load, model the body's joint angles, and the walk space reconstructs a walk it was not
fitted on (CMU 02_01) better than the jump space does; `--prior` resolves their names."""

from pathlib import Path

import numpy as np
import pytest

from physcap_jax.app.capture import load_prior
from physcap_jax.body.models import get_body_model
from physcap_jax.mocap.bundled import BUNDLED, bundled_names

CMU = Path(__file__).resolve().parents[2] / "shared" / "data" / "mocap" / "cmu" / "02_01.bvh"


def test_bundled_spaces_load_and_model_the_joint_angles():
    body = get_body_model("vondrak18")
    assert bundled_names() == tuple(BUNDLED) == ("walk", "jump")
    for name in bundled_names():
        sp = load_prior(name)
        assert sp.name == name and sp.root == "none"
        assert sp.n_angles == body.ndof - 6 and 1 <= sp.dim < sp.n_angles
        assert not any("02_01" in c or "131_03" in c for c in BUNDLED[name])  # held out
    auto = load_prior("auto")
    assert [n for n, _ in auto] == ["none", "walk", "jump"] and auto[0][1] is None
    with pytest.raises(ValueError, match="not a bundled pose space"):
        load_prior("swim")


@pytest.mark.skipif(not CMU.is_file(), reason="needs ../shared/data")
def test_walk_space_reconstructs_a_held_out_walk():
    from physcap_jax.mocap.load import load_clip
    from physcap_jax.mocap.pca import pose_angles
    from physcap_jax.mocap.retarget import retarget_clip

    q = retarget_clip(load_clip(CMU).frames(0, 60)).q
    ang = np.asarray(pose_angles(np.asarray(q, np.float32), "none"))

    def err(name, mean_only=False):
        sp = load_prior(name)
        t = sp.project(ang)
        rec = np.asarray(sp.reconstruct(0 * t if mean_only else t))
        d = np.angle(np.exp(1j * (rec - ang)))  # wrapped angle differences
        return float(np.sqrt(np.mean(d ** 2)))

    # measured: walk 0.21 rad rms over the 37 angles (its mean pose alone 0.26), jump 0.23:
    # the components carry over to another subject's walk, the subjects' styles do not
    walk, jump = err("walk"), err("jump")
    assert walk < jump and walk < 0.9 * err("walk", mean_only=True), (walk, jump)
    assert walk < 0.25
