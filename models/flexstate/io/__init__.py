"""On disk: datasets (``data``), the model file (``persist``), the shipped models (``zoo``)."""
