"""Curation: non-destructive edits of recorded sessions, fast frame access, export and import.

Nothing in this package ever writes to a recording. Edits live in the catalog
(:mod:`server.catalog.edits`); the arithmetic that turns a recording plus its edits into the
session's effective frames is :mod:`server.curate.edit_rules`.
"""
