"""Adapters from the engine to the web: FastAPI (API, pages) and viser (3-D view). No math here."""
