"""The paper's published figures that the reports compare with, in one place.

Idei, H., Ohata, W., Yamashita, Y., Ogata, T. & Tani, J. Emergence of sensory
attenuation based upon the free-energy principle. Sci. Rep. 12, 14542 (2022),
doi:10.1038/s41598-022-18207-7. The numbers and where they come from:
docs/model.md#statistics and docs/semantics.md#reference-numbers-of-the-published-network.
"""

from __future__ import annotations

__all__ = [
    "CITATION",
    "PAPER_TESTS",
    "PUBLISHED_TRAINING",
    "paper_test_text",
    "paper_tests_sentence",
]

#: How the reports name the paper.
CITATION = "Idei et al. (2022), Sci. Rep. 12:14542"

#: Fig. 4a–b: the paired t-tests over 10 networks, self vs external context: (t, df, p).
PAPER_TESTS: dict[str, tuple[float, int, float]] = {
    "posterior response": (-3.38, 9, 0.0082),
    "prior sigma": (-3.32, 9, 0.0089),
}

#: The published network on its training data at epoch 200,000, published formulas:
#: measure → sensory area → (self, external).
PUBLISHED_TRAINING: dict[str, dict[str, tuple[float, float]]] = {
    "posterior response": {"proprioception": (0.038, 0.270), "exteroception": (0.018, 0.265)},
    "prior sigma": {"proprioception": (0.065, 0.290), "exteroception": (0.045, 0.255)},
}


def paper_test_text(measure: str, minus: str = "-") -> str:
    """The paper's test of ``measure`` as text, e.g. ``"t(9) = -3.38, p = 0.0082"``; "" when
    the paper has none. ``minus``: the sign to write (``"−"`` for prose).

    Args:
      measure: the measure's name (a key of ``PAPER_TESTS``).
      minus: the sign to write (``"−"`` for prose).
    """
    found = PAPER_TESTS.get(measure)
    if found is None:
        return ""
    t, df, p = found
    return f"t({df}) = {t}, p = {p}".replace("-", minus)


def paper_tests_sentence(minus: str = "−") -> str:
    """Both of the paper's tests in one phrase: "posterior response t(9) = −3.38, p = 0.0082; prior sigma …".

    Args:
      minus: the sign to write.
    """
    return "; ".join(f"{m} {paper_test_text(m, minus)}" for m in PAPER_TESTS)
