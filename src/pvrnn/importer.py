"""Import the authors' trained network
(``model_*.pth`` + ``generate_*.npy``, [docs/semantics.md#the-authors-files](../semantics.md#the-authors-files)).

Needs PyTorch, only to unpickle the authors' files (the optional extra
``pip install 'pvrnn[torch]'``). The core package never imports torch.

The published model has the baseline architecture (executive 1 latent; association
15 units / 3 latents; proprioception and exteroception 15 units / 1 latent each;
τ = 4 for units 0–6 and τ = 2 for units 7–14), which maps one-to-one onto
[`pvrnn.model.Weights`][pvrnn.model.Weights].
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .checkpoint import save_checkpoint
from .config import ExperimentConfig, ModelConfig
from .ensemble import LearningState, optimizer
from .errors import CheckpointError
from .model import AreaWeights, Posterior, Weights, network_key

__all__ = ["read_published", "published_config", "import_published", "import_to_checkpoint"]

#: (prefix of the area in the state_dict, prefix of its results in generate_*.npy)
_SENSORY_PREFIXES = (
    ("prop.layers.0", "prop", "prop_out.layer.0.weight"),
    ("vision.layers.0", "vision", "vision_out.layer.0.weight"),
)


def _torch():
    try:
        import torch
    except ImportError:
        raise ImportError(
            "importing the authors' .pth/.npy files needs PyTorch: "
            "pip install 'pvrnn[torch]' (or pip install torch==2.13.0)"
        ) from None
    return torch


def read_published(model_path: str | Path, generate_path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """The authors' state_dict and result dict as NumPy arrays (lists stay lists)."""
    torch = _torch()
    model_path, generate_path = Path(model_path), Path(generate_path)
    for p in (model_path, generate_path):
        if not p.is_file():
            raise CheckpointError(f"{p}: no such file")
    try:
        state = torch.load(model_path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(f"{model_path}: not a readable PyTorch state_dict ({err})") from None
    try:
        result = np.load(generate_path, allow_pickle=True).item()
    except Exception as err:
        raise CheckpointError(f"{generate_path}: not the authors' result dictionary ({err})") from None

    def conv(v):
        if isinstance(v, (list, tuple)):
            return [conv(x) for x in v]
        return v.detach().cpu().numpy() if hasattr(v, "detach") else v

    return {k: conv(v) for k, v in state.items()}, {k: conv(v) for k, v in result.items()}


def published_config() -> ExperimentConfig:
    """The configuration of the published network: the paper's defaults, one network."""
    from dataclasses import replace

    base = ExperimentConfig()
    return replace(base, train=replace(base.train, networks=1, epochs=200_000))


def _get(state: dict, key: str, shape: tuple[int, ...], source: Path) -> np.ndarray:
    if key not in state:
        raise CheckpointError(f"{source}: no entry {key!r}; not the published PV-RNN model")
    v = np.asarray(state[key], np.float32)
    if v.shape != shape:
        raise CheckpointError(f"{source}: {key} has shape {v.shape}, expected {shape}")
    return v


def import_published(
    model_path: str | Path, generate_path: str | Path, epoch: int = 200_000
) -> tuple[LearningState, ExperimentConfig]:
    """The published network as a one-network [`LearningState`][pvrnn.ensemble.LearningState] (fresh Adam state)."""
    model_path = Path(model_path)
    state, result = read_published(model_path, generate_path)
    config = published_config()
    m: ModelConfig = config.model
    S, T = np.asarray(state.get("top.layers.1.A.0", np.zeros((0, 0, 0)))).shape[:2]
    if S == 0:
        raise CheckpointError(f"{model_path}: no adaptive variables 'top.layers.1.A.0'")

    def one(x: np.ndarray) -> jax.Array:
        """An array as the leaf of a one-network ensemble: (...) -> (1, ...)."""
        return jnp.asarray(x)[None]

    def area(prefix: str, d: int, z: int, above: int) -> AreaWeights:
        return AreaWeights(
            recurrent=one(_get(state, f"{prefix}.d_to_h.weight", (d, d), model_path)),
            latent=one(_get(state, f"{prefix}.z_to_h.weight", (d, z), model_path)),
            top_down=one(_get(state, f"{prefix}.hd_to_h.weight", (d, above), model_path)),
            prior=one(_get(state, f"{prefix}.d_to_z.weight", (2 * z, d), model_path)),
        )

    A = m.association
    areas = [area("top.layers.1", A.d_units, A.z_units, m.executive_z_units)]
    readouts: list[jax.Array] = []
    posts: list[jax.Array] = []
    for (prefix, _, out_key), s in zip(_SENSORY_PREFIXES, m.sensory):
        areas.append(area(prefix, s.d_units, s.z_units, A.d_units))
        readouts.append(one(_get(state, out_key, (s.dim, s.d_units), model_path)))

    def adaptive(key: str, z: int) -> np.ndarray:
        a = _get(state, key, (S, T, 2 * z), model_path)  # (S, T, [μ…, σ…])
        return np.swapaxes(a.reshape(S, T, 2, z), 0, 1)  # (T, S, 2, z)

    posts.append(one(adaptive("top.layers.1.A.0", A.z_units)))
    for (prefix, _, _), s in zip(_SENSORY_PREFIXES, m.sensory):
        posts.append(one(adaptive(f"{prefix}.A.0", s.z_units)))
    exe = _get(state, "top.layers.0.A.0", (S, T, 2 * m.executive_z_units), model_path)[:, 0]
    exe = exe.reshape(S, 2, m.executive_z_units)

    def bias(key: str, index: int, d: int) -> np.ndarray:
        try:
            b = np.asarray(result[key][index], np.float32)
        except (KeyError, IndexError, TypeError):
            raise CheckpointError(f"{generate_path}: no bias {key}[{index}]") from None
        if b.shape != (d,):
            raise CheckpointError(f"{generate_path}: {key}[{index}] has shape {b.shape}, expected ({d},)")
        return b

    bias_arrays = [bias("top_bias_d", 1, A.d_units)]
    bias_arrays += [bias(f"{short}_bias_d", 0, s.d_units) for (_, short, _), s in zip(_SENSORY_PREFIXES, m.sensory)]

    weights = Weights(tuple(areas), tuple(readouts))
    posterior = Posterior(one(exe), tuple(posts))
    biases = tuple(one(b) for b in bias_arrays)
    opt_state = jax.vmap(optimizer(config.train).init)((weights, posterior))
    keys = network_key(0)[None]
    return LearningState(weights, biases, posterior, opt_state, keys, (0,), epoch), config


def import_to_checkpoint(
    model_path: str | Path, generate_path: str | Path, out_path: str | Path, data_is_self: np.ndarray | None = None
) -> Path:
    """Import the published network and write it as a pvrnn checkpoint file."""
    state, config = import_published(model_path, generate_path)
    S = state.posterior.areas[0].shape[2]
    is_self = np.arange(S) < S // 2 if data_is_self is None else np.asarray(data_is_self, bool)
    meta = {"imported_from": [str(model_path), str(generate_path)], "is_self": is_self.astype(int).tolist()}
    return save_checkpoint(out_path, state, config, meta)
