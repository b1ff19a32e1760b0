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

import io
import pickle
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .checkpoint import save_checkpoint
from .config import ExperimentConfig, ModelConfig
from .ensemble import LearningState, optimizer
from .errors import CheckpointError, MissingDependency
from .model import AreaWeights, Posterior, Weights, network_key

__all__ = ["read_published", "read_result_dict", "published_config", "import_published", "import_to_checkpoint"]

#: (prefix of the area in the state_dict, prefix of its results in generate_*.npy)
_SENSORY_PREFIXES = (
    ("prop.layers.0", "prop", "prop_out.layer.0.weight"),
    ("vision.layers.0", "vision", "vision_out.layer.0.weight"),
)


def _torch():
    try:
        import torch
    except ImportError:
        raise MissingDependency(
            "importing the authors' .pth/.npy files needs PyTorch: "
            "pip install 'pvrnn[torch]' (or pip install torch==2.13.0)"
        ) from None
    return torch


def _allowed_globals(torch) -> dict[tuple[str, str], Callable]:
    """What the authors' generate_*.npy may rebuild: NumPy arrays, ordered dicts and torch tensors.

    The file is a pickled dict of torch tensors
    ([docs/semantics.md#the-authors-files](../semantics.md#the-authors-files));
    a tensor's storage is a nested ``torch.save`` blob, read here with torch's own
    restricted loader (``weights_only=True``) instead of the unrestricted one its
    pickle names. Anything else (``os.system``, ``builtins.eval``, ...) is refused.
    """
    import collections

    reconstruct = np._core.multiarray._reconstruct  # type: ignore[attr-defined]

    def storage_from_bytes(blob: bytes):
        return torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)

    return {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("numpy.core.multiarray", "_reconstruct"): reconstruct,
        ("numpy._core.multiarray", "_reconstruct"): reconstruct,
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
        ("torch.storage", "_load_from_bytes"): storage_from_bytes,
    }


class _RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that rebuilds only the globals it is given; any other one is refused, unrun."""

    def __init__(self, file, allowed: dict[tuple[str, str], Callable]):
        super().__init__(file)
        self._allowed = allowed

    def find_class(self, module: str, name: str):
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"refused to rebuild {module}.{name}") from None


def read_result_dict(path: str | Path) -> dict:
    """The authors' result dictionary (``generate_*.npy``), unpickled without running foreign code.

    The ``.npy`` holds a 0-d object array whose pickle may name only the globals of
    `_allowed_globals`; a file naming any other (which an ordinary
    ``np.load(..., allow_pickle=True)`` would call) is refused before anything runs.

    Args:
      path: the ``generate_*.npy`` file.
    """
    torch = _torch()
    path = Path(path)
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = (
                np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            )
            shape, _, dtype = read_header(f)
            if dtype.kind != "O" or shape != ():
                raise CheckpointError(
                    f"{path}: holds a {dtype} array of shape {shape}; expected the authors' result "
                    "dictionary (a pickled dict of tensors)"
                )
            value = _RestrictedUnpickler(f, _allowed_globals(torch)).load()
    except CheckpointError:
        raise
    except pickle.UnpicklingError as err:
        raise CheckpointError(f"{path}: {err}; not the authors' result dictionary, nothing of it was run") from None
    except Exception as err:  # a truncated or foreign file: numpy's and pickle's own errors
        raise CheckpointError(f"{path}: not the authors' result dictionary ({type(err).__name__}: {err})") from None
    result = value.item() if isinstance(value, np.ndarray) and value.shape == () else value
    if not isinstance(result, dict):
        raise CheckpointError(f"{path}: holds a {type(result).__name__}, expected the authors' result dictionary")
    return result


def _read_state_dict(path: Path, torch) -> dict:
    """The authors' ``model_*.pth`` state_dict, read by torch's restricted loader."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # torch's own message advises weights_only=False, which would run the file's code
        raise CheckpointError(
            f"{path}: holds pickled Python objects (e.g. a whole model), not a PyTorch state_dict of "
            "tensors; nothing of it was run. Give the authors' model_*.pth"
        ) from None
    except Exception as err:
        raise CheckpointError(f"{path}: not a readable PyTorch state_dict ({type(err).__name__}: {err})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: holds a {type(state).__name__}, expected a PyTorch state_dict (a dict)")
    return state


def read_published(model_path: str | Path, generate_path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """The authors' state_dict and result dict as NumPy arrays (lists stay lists).

    Args:
      model_path: the authors' ``model_*.pth`` (a PyTorch state_dict).
      generate_path: the authors' ``generate_*.npy`` of the same network
        ([`read_result_dict`][pvrnn.importer.read_result_dict]).
    """
    torch = _torch()
    model_path, generate_path = Path(model_path), Path(generate_path)
    for p in (model_path, generate_path):
        if not p.is_file():
            raise CheckpointError(f"{p}: no such file")
    state = _read_state_dict(model_path, torch)
    result = read_result_dict(generate_path)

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


def _sequences_and_steps(state: dict, model: ModelConfig, source: Path) -> tuple[int, int]:
    """(S, T) of the published adaptive variables: the association's, (S, T, 2 z)."""
    if "top.layers.1.A.0" not in state:
        raise CheckpointError(f"{source}: no adaptive variables 'top.layers.1.A.0'; not the published PV-RNN model")
    adaptive = np.asarray(state["top.layers.1.A.0"])
    if adaptive.ndim != 3 or adaptive.shape[0] == 0:
        raise CheckpointError(
            f"{source}: top.layers.1.A.0 (the association's adaptive variables) has shape "
            f"{adaptive.shape}, expected (sequences, steps, {2 * model.association.z_units})"
        )
    return adaptive.shape[0], adaptive.shape[1]


def _one(x: np.ndarray) -> jax.Array:
    """An array as the leaf of a one-network ensemble: (...) -> (1, ...)."""
    return jnp.asarray(x)[None]


def _published_weights(state: dict, m: ModelConfig, source: Path) -> Weights:
    """The published connection weights: the association's, then each sensory area's with its readout."""

    def area(prefix: str, d: int, z: int, above: int) -> AreaWeights:
        return AreaWeights(
            recurrent=_one(_get(state, f"{prefix}.d_to_h.weight", (d, d), source)),
            latent=_one(_get(state, f"{prefix}.z_to_h.weight", (d, z), source)),
            top_down=_one(_get(state, f"{prefix}.hd_to_h.weight", (d, above), source)),
            prior=_one(_get(state, f"{prefix}.d_to_z.weight", (2 * z, d), source)),
        )

    A = m.association
    areas = [area("top.layers.1", A.d_units, A.z_units, m.executive_z_units)]
    readouts: list[jax.Array] = []
    for (prefix, _, out_key), s in zip(_SENSORY_PREFIXES, m.sensory):
        areas.append(area(prefix, s.d_units, s.z_units, A.d_units))
        readouts.append(_one(_get(state, out_key, (s.dim, s.d_units), source)))
    return Weights(tuple(areas), tuple(readouts))


def _published_posterior(state: dict, m: ModelConfig, S: int, T: int, source: Path) -> Posterior:
    """The published adaptive variables: the executive's (S, 2, z) at t = 0, each area's (T, S, 2, z)."""

    def adaptive(key: str, z: int) -> np.ndarray:
        a = _get(state, key, (S, T, 2 * z), source)  # (S, T, [μ…, σ…])
        return np.swapaxes(a.reshape(S, T, 2, z), 0, 1)  # (T, S, 2, z)

    posts = [_one(adaptive("top.layers.1.A.0", m.association.z_units))]
    for (prefix, _, _), s in zip(_SENSORY_PREFIXES, m.sensory):
        posts.append(_one(adaptive(f"{prefix}.A.0", s.z_units)))
    exe = _get(state, "top.layers.0.A.0", (S, T, 2 * m.executive_z_units), source)[:, 0]
    exe = exe.reshape(S, 2, m.executive_z_units)
    return Posterior(_one(exe), tuple(posts))


def _published_biases(result: dict, m: ModelConfig, source: str | Path) -> tuple[jax.Array, ...]:
    """The published unit biases (the association's, then each sensory area's), from the result dict."""

    def bias(key: str, index: int, d: int) -> np.ndarray:
        try:
            b = np.asarray(result[key][index], np.float32)
        except (KeyError, IndexError, TypeError):
            raise CheckpointError(f"{source}: no bias {key}[{index}]") from None
        if b.shape != (d,):
            raise CheckpointError(f"{source}: {key}[{index}] has shape {b.shape}, expected ({d},)")
        return b

    arrays = [bias("top_bias_d", 1, m.association.d_units)]
    arrays += [bias(f"{short}_bias_d", 0, s.d_units) for (_, short, _), s in zip(_SENSORY_PREFIXES, m.sensory)]
    return tuple(_one(b) for b in arrays)


def import_published(
    model_path: str | Path, generate_path: str | Path, epoch: int = 200_000
) -> tuple[LearningState, ExperimentConfig]:
    """The published network as a one-network [`LearningState`][pvrnn.ensemble.LearningState] (fresh Adam state).

    Returns the state and its configuration
    ([`published_config`][pvrnn.importer.published_config]). Raises
    [`CheckpointError`][pvrnn.errors.CheckpointError] naming the file and entry for a
    missing entry or a shape that is not the baseline architecture's.

    Args:
      model_path: the authors' ``model_*.pth`` (weights and adaptive variables).
      generate_path: the authors' ``generate_*.npy`` of the same network (its unit biases).
      epoch: the epoch recorded in the state (the published network learned 200,000).
    """
    model_path = Path(model_path)
    state, result = read_published(model_path, generate_path)
    config = published_config()
    m: ModelConfig = config.model
    S, T = _sequences_and_steps(state, m, model_path)
    weights = _published_weights(state, m, model_path)
    posterior = _published_posterior(state, m, S, T, model_path)
    biases = _published_biases(result, m, generate_path)
    opt_state = jax.vmap(optimizer(config.train).init)((weights, posterior))
    keys = network_key(0)[None]
    return LearningState(weights, biases, posterior, opt_state, keys, (0,), epoch), config


def import_to_checkpoint(
    model_path: str | Path, generate_path: str | Path, out_path: str | Path, data_is_self: np.ndarray | None = None
) -> Path:
    """Import the published network and write it as a pvrnn checkpoint file.

    Returns the checkpoint's path.

    Args:
      model_path: the authors' ``model_*.pth``.
      generate_path: the authors' ``generate_*.npy`` of the same network.
      out_path: the checkpoint file to write.
      data_is_self: (S,) bool, which training sequences are self-produced, recorded in
        the checkpoint; None for the authors' layout (the first half).
    """
    state, config = import_published(model_path, generate_path)
    S = state.posterior.areas[0].shape[2]
    is_self = np.arange(S) < S // 2 if data_is_self is None else np.asarray(data_is_self, bool)
    meta = {"imported_from": [str(model_path), str(generate_path)], "is_self": is_self.astype(int).tolist()}
    return save_checkpoint(out_path, state, config, meta)
