"""A griffe extension for the API reference: the docstrings' reST roles (``:class:`Device```,
``:meth:`Device.run```) are shown as code, as Markdown has no roles."""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:class|meth|func|attr|data|mod|exc|obj):`~?([^`]+)`")


class RolesAsCode(griffe.Extension):
    """Rewrite every docstring's roles as inline code."""

    def on_object(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = ROLE.sub(r"`\1`", obj.docstring.value)
