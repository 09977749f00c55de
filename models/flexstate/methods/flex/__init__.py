"""flexstate's own method (``--method flex``, the default): object silhouettes, a calibrated
read-out per time, the scene check, and the back-off to the paper's HMM."""
