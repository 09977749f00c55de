"""flexstate's Zenoh clients: subscriber, query client and replay load generator.

Importable without OpenCV or scikit-learn: only zenoh, msgpack and numpy.
"""

__all__: list[str] = []
