"""flexstate's learning core: shape contexts -> shapemes -> PCA + GMM states -> per-action HMMs.

Pure functions and estimators, numpy in, numpy out; no threads, sockets, clocks or
logging setup (those belong to the service and the CLI).
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
