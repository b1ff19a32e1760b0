"""The authors' trained network, imported, computes what the published model computes."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

# the imports below need torch, so they come after the skip
from pvrnn import checkpoint, learning  # noqa: E402
from pvrnn.importer import import_published, import_to_checkpoint, read_published  # noqa: E402
from reference import run as reference_run  # noqa: E402


@pytest.fixture(scope="module")
def imported(published):
    d = published / "trained_model"
    state, config = import_published(d / "model_00200000.pth", d / "generate_00200000.npy")
    sd, res = read_published(d / "model_00200000.pth", d / "generate_00200000.npy")
    return state, config, sd, res


def _reference_from_state_dict(sd, res):
    """docs/model.md#one-time-step applied to the raw published arrays (float64, noise-free)."""

    def area(prefix, bias, out=None):
        p = {
            "dd": sd[f"{prefix}.d_to_h.weight"],
            "dz": sd[f"{prefix}.z_to_h.weight"],
            "top": sd[f"{prefix}.hd_to_h.weight"],
            "prior": sd[f"{prefix}.d_to_z.weight"],
            "bias": bias,
        }
        p = {k: np.asarray(v, float) for k, v in p.items()}
        if out is not None:
            p["out"] = np.asarray(sd[out], float)
        return p

    params = {
        "assoc": area("top.layers.1", res["top_bias_d"][1]),
        "sensory": [
            area("prop.layers.0", res["prop_bias_d"][0], "prop_out.layer.0.weight"),
            area("vision.layers.0", res["vision_bias_d"][0], "vision_out.layer.0.weight"),
        ],
    }

    def adaptive(key, z):
        a = np.asarray(sd[key], float)
        return np.stack([a[..., :z], a[..., z:]], axis=-2)  # (S, T, 2, z)

    a = {
        "assoc": adaptive("top.layers.1.A.0", 3),
        "sensory": [adaptive("prop.layers.0.A.0", 1), adaptive("vision.layers.0.A.0", 1)],
    }
    a_exe = adaptive("top.layers.0.A.0", 1)[:, 0]
    return reference_run(params, a_exe, a)


def test_imported_predictions_equal_the_published_model(imported):
    state, config, sd, res = imported
    traj = learning.ensemble_pass(state, config.model, "mean")
    ref = _reference_from_state_dict(sd, res)
    for k in range(2):
        ours = np.swapaxes(np.asarray(traj.predictions[k])[0], 0, 1)
        np.testing.assert_allclose(ours, ref["pred"][k], atol=1e-4)
    for k in range(3):
        np.testing.assert_allclose(np.swapaxes(np.asarray(traj.d[k])[0], 0, 1), ref["d"][k], atol=1e-4)


def test_imported_posterior_matches_the_published_record(imported):
    state, config, sd, res = imported
    traj = learning.ensemble_pass(state, config.model, "mean")
    # the record was taken in the forward pass before the last Adam step (lr 0.001),
    # so the posterior means differ by at most about one step
    np.testing.assert_allclose(np.swapaxes(np.asarray(traj.posterior[0].mu)[0], 0, 1), res["top_mu_q"][1], atol=2e-3)
    np.testing.assert_allclose(np.asarray(traj.executive_posterior.mu)[0], res["top_mu_q"][0][:, 0], atol=2e-3)


def test_import_writes_a_loadable_checkpoint(published, tmp_path):
    d = published / "trained_model"
    path = import_to_checkpoint(d / "model_00200000.pth", d / "generate_00200000.npy", tmp_path / "imported.npz")
    state, config, meta = checkpoint.load_checkpoint(path)
    assert state.epoch == 200_000 and state.networks == 1
    assert sum(meta["is_self"]) == 24
