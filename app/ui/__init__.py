"""The review page: static HTML, CSS and JavaScript modules served at ``/ui`` (package data)."""
