"""ModNN building-control service.

Layers point one way: ``api -> domain -> storage`` and ``domain -> ml``.
``service.ml`` imports only torch and numpy; nothing imports the web layer.
"""

__version__ = "0.1.0"
