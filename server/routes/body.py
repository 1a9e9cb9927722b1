"""The base of every request body: unknown fields, non-finite numbers and huge strings refused.

A typo'd or stale field (``"export": true`` where the field is ``after``) used to be dropped
without a word, and the request "succeeded" doing something else; ``Infinity`` passed
``ge=0`` checks and reached config files as non-JSON. Every body model derives from
:class:`Body`, so each of these is a 422 that names the field.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

MAX_STR = 4096  # characters in any string field (paths, ids, names); fields may say less


class Body(BaseModel):
    """A request body: extra fields forbidden, NaN/Infinity refused, strings bounded."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, str_max_length=MAX_STR)
