"""HTTP layer: app factory, routers, schemas, error mapping, ``modnn serve``.

``from service.api.app import create_app``; reusable dependencies live in
``service.api.deps``; the error mapping in ``service.api.errors``.
"""
