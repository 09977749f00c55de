"""flexstate's learning core: the methods (``methods``: the contract, ``paper``, ``flex``,
``events``), their evaluation (``evaluation``), datasets, model files and the shipped models
(``io``), and the simulators (``sim``).

Pure functions and estimators, numpy in, numpy out; no threads, sockets, clocks or
logging setup (those belong to the service and the CLI).
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
