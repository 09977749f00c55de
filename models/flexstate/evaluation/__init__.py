"""Evaluation: the paper's protocol and its plots (``evaluate``), both methods on the same
splits (``early``)."""
