"""Acquisition rules that live outside alwork, registered by entry point.

A rule is an entry point of the group ``alwork.strategies``: a
:class:`alwork.acquire.strategies.Strategy` or a bare selection function with the built-in
rules' signature ``(candidates, budget, context) -> selection``; its entry point name is
what ``--strategy`` and a study's ``strategies`` take. Built-in names always win.
"""

from __future__ import annotations

from typing import Any

from alwork.entry_points import load_entry_point, registered

STRATEGY_GROUP = "alwork.strategies"


def plugin_strategy(name: str) -> Any:
    """What the entry point ``name`` of the group ``alwork.strategies`` holds (a
    ``Strategy`` or a selection function; :func:`alwork.acquire.strategies.get_strategy`
    makes it a strategy), or None."""
    ep = registered(STRATEGY_GROUP).get(name)
    if ep is None:
        return None
    return load_entry_point(ep, "strategy")


def plugin_strategy_names() -> list[str]:
    return sorted(registered(STRATEGY_GROUP))
