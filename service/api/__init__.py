"""The HTTP service (FastAPI): `create_app(settings)` in `service.api.app`, routers in `service.api.routes`.

The API process validates, authenticates, stores and answers; everything that needs the simulator or
the actor runs in planning worker processes through `service.planning.usecases`.
"""
