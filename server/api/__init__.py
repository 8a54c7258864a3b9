"""The REST API routers (one module per resource), included by server.app."""
