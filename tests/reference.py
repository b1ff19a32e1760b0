"""A plain NumPy (float64) transcription of docs/model.md#one-time-step, written step by step with
per-area loops, as an independent reference for the JAX model."""

from __future__ import annotations

import numpy as np


def taus(d: int, groups=(4.0, 2.0)) -> np.ndarray:
    base = d // len(groups)
    counts = [base] * len(groups)
    counts[-1] += d - base * len(groups)
    return np.repeat(np.asarray(groups, float), counts)


def run(params: dict, a_exe: np.ndarray, a: dict, eps: dict | None = None, tau_groups=(4.0, 2.0)):
    """Generate S sequences of T steps.

    params: {"assoc": {"dd","dz","top","prior","bias"}, "sensory": [same + "out"]} with
      PyTorch (out, in) weights; a_exe (S, 2, zC); a["assoc"] (S, T, 2, z),
      a["sensory"] list of (S, T, 2, z); eps like a (S, T, z) and eps["exe"] (S, T, zC)
      or None for the posterior mean.
    Returns dict of predictions per sensory area (S, T, dim), d per area, prior mu/sigma.
    """
    S, T = a["assoc"].shape[:2]
    areas = [params["assoc"]] + list(params["sensory"])
    adapt = [a["assoc"]] + list(a["sensory"])
    n = len(areas)
    h = [np.zeros((S, p["dd"].shape[0])) for p in areas]
    d = [np.zeros_like(x) for x in h]
    tau = [taus(p["dd"].shape[0], tau_groups) for p in areas]
    out = {
        "pred": [np.zeros((S, T, p["out"].shape[0])) for p in areas[1:]],
        "d": [np.zeros((S, T, p["dd"].shape[0])) for p in areas],
        "mu_p": [np.zeros((S, T, p["dz"].shape[1])) for p in areas],
        "sigma_p": [np.zeros((S, T, p["dz"].shape[1])) for p in areas],
    }
    mu_c = np.tanh(a_exe[:, 0])
    sigma_c = np.exp(a_exe[:, 1])
    for t in range(T):
        zc = mu_c + (0 if eps is None else sigma_c * eps["exe"][:, t])
        new_d: list[np.ndarray] = []
        for k in range(n):
            p = areas[k]
            z_dim = p["dz"].shape[1]
            pri = d[k] @ p["prior"].T
            out["mu_p"][k][:, t] = np.tanh(pri[:, :z_dim])
            out["sigma_p"][k][:, t] = np.exp(pri[:, z_dim:])
            mu_q = np.tanh(adapt[k][:, t, 0])
            sig_q = np.exp(adapt[k][:, t, 1])
            z = mu_q + (0 if eps is None else sig_q * eps["areas"][k][:, t])
            above = zc if k == 0 else new_d[0]
            inp = d[k] @ p["dd"].T + z @ p["dz"].T + above @ p["top"].T + p["bias"]
            h[k] = (1 - 1 / tau[k]) * h[k] + inp / tau[k]
            new_d.append(np.tanh(h[k]))
        d = new_d
        for k in range(n):
            out["d"][k][:, t] = d[k]
        for k in range(1, n):
            out["pred"][k - 1][:, t] = np.tanh(d[k] @ areas[k]["out"].T)
    return out
