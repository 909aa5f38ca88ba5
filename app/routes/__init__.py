"""HTTP routes: one module per resource, each with a ``router``; :func:`app.main.create_app`
includes them (health at the root, the rest under ``/api/v1``). Routes translate HTTP to
calls of the domain layer (:mod:`app.loop`) and never import each other."""
