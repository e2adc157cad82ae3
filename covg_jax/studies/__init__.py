"""Studies built on sweeps: paper A's section IV (``reproduce``), fault robustness (``robustness``)
and the QP problem sets of the solver benchmarks (``qp_problems``, ``qp_collect``)."""
