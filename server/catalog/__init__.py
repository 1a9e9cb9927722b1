"""The SQLite catalog: sessions, edits, datasets, runs and jobs. All SQL lives in this package."""

from server.catalog.db import Catalog, CatalogError

__all__ = ["Catalog", "CatalogError"]
