"""Chat-message spaces and action parsing shared by every env in this package.

Observations are lists of OpenAI chat message dicts and actions are assistant message dicts (or a plain
string); this module defines the two Gymnasium spaces for them and turns a raw action into content plus
validated tool calls, collecting what is wrong with it instead of raising. It does not execute anything.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces

OBSERVATION_ROLES = ("system", "user", "tool")
_SAMPLE_WORDS = ("hello", "order", "help", "thanks", "return", "cancel", "yes", "no", "item", "address")


class ChatMessages(spaces.Space[list]):
    """A list of chat messages: dicts with a ``role`` in ``roles`` and a string ``content``."""

    def __init__(self, roles: tuple[str, ...] = OBSERVATION_ROLES, seed: int | np.random.Generator | None = None):
        super().__init__(shape=None, dtype=None, seed=seed)
        self.roles = tuple(roles)

    @property
    def is_np_flattenable(self) -> bool:
        return False

    def contains(self, x: Any) -> bool:
        return isinstance(x, list) and all(
            isinstance(m, dict) and m.get("role") in self.roles and isinstance(m.get("content"), str) for m in x
        )

    def sample(self, mask: Any = None, probability: Any = None) -> list:
        words = self.np_random.choice(_SAMPLE_WORDS, size=int(self.np_random.integers(1, 6)))
        return [{"role": str(self.np_random.choice(self.roles)), "content": " ".join(words)}]

    def __repr__(self) -> str:
        return f"ChatMessages(roles={self.roles})"

    def __eq__(self, other: Any) -> bool:
        return isinstance(other, ChatMessages) and other.roles == self.roles


class AssistantAction(spaces.Space[Any]):
    """An assistant turn: a plain string, or ``{"role": "assistant", "content": str | None, "tool_calls": [...]}``.

    ``contains`` checks the shape only; the envs still accept anything and report what is malformed.
    """

    def __init__(self, seed: int | np.random.Generator | None = None):
        super().__init__(shape=None, dtype=None, seed=seed)

    @property
    def is_np_flattenable(self) -> bool:
        return False

    def contains(self, x: Any) -> bool:
        if isinstance(x, str):
            return True
        if not isinstance(x, dict) or x.get("role", "assistant") != "assistant":
            return False
        content, calls = x.get("content"), x.get("tool_calls")
        return (content is None or isinstance(content, str)) and (calls is None or isinstance(calls, list))

    def sample(self, mask: Any = None, probability: Any = None) -> str:
        """A short random sentence (samples are text replies; tool calls depend on the env's tools)."""
        return " ".join(self.np_random.choice(_SAMPLE_WORDS, size=int(self.np_random.integers(1, 8))))

    def __repr__(self) -> str:
        return "AssistantAction()"

    def __eq__(self, other: Any) -> bool:
        return isinstance(other, AssistantAction)


@dataclass
class ToolCallRequest:
    """One tool call from an action; ``error`` is set when it cannot be executed as given."""

    id: str
    name: str
    arguments: dict = field(default_factory=dict)
    error: str | None = None


@dataclass
class ParsedAction:
    """An action split into text content and tool calls; ``error`` is set when the whole message is unusable."""

    content: str | None
    tool_calls: list[ToolCallRequest]
    error: str | None = None

    @property
    def has_text(self) -> bool:
        return bool(self.content and self.content.strip())


EMPTY_MESSAGE = "Error: empty message; send text to the user or call a tool."


def parse_action(action: Any, call_id_prefix: str, role: str = "assistant") -> ParsedAction:
    """Normalize an action (or, with ``role="user"``, a user simulator's reply); tool calls without an id get
    ``f"{call_id_prefix}_{i}"`` so replays are deterministic."""
    if isinstance(action, str):
        action = {"role": role, "content": action}
    if not isinstance(action, dict):
        return ParsedAction(None, [], f"Error: an action must be a str or an {role} message dict, got {type(action).__name__}.")
    if action.get("role", role) != role:
        return ParsedAction(None, [], f"Error: the action's role must be {role!r}, got {action.get('role')!r}.")
    content = action.get("content")
    if content is not None and not isinstance(content, str):
        return ParsedAction(None, [], f"Error: message content must be a string or null, got {type(content).__name__}.")
    raw_calls = action.get("tool_calls") or []
    if not isinstance(raw_calls, list):
        return ParsedAction(content, [], "Error: tool_calls must be a list.")
    calls = [_parse_tool_call(raw, f"{call_id_prefix}_{i}") for i, raw in enumerate(raw_calls)]
    parsed = ParsedAction(content, calls)
    if not calls and not parsed.has_text:
        parsed.error = EMPTY_MESSAGE
    return parsed


def _parse_tool_call(raw: Any, default_id: str) -> ToolCallRequest:
    if not isinstance(raw, dict):
        return ToolCallRequest(default_id, "", error=f"Error: a tool call must be a dict, got {type(raw).__name__}.")
    call_id = raw.get("id") if isinstance(raw.get("id"), str) and raw.get("id") else default_id
    function = raw.get("function", raw)  # also accept the flat {"name", "arguments"} form
    name = function.get("name") if isinstance(function, dict) else None
    if not isinstance(name, str) or not name:
        return ToolCallRequest(call_id, "", error="Error: tool call without a function name.")
    arguments = function.get("arguments", {})
    if isinstance(arguments, str):
        try:
            # An empty string is what several chat templates emit for a call without arguments.
            arguments = json.loads(arguments) if arguments.strip() else {}
        except json.JSONDecodeError as exc:
            return ToolCallRequest(call_id, name, error=f"Error: arguments of '{name}' are not valid JSON: {exc}.")
    if not isinstance(arguments, dict) or not all(isinstance(key, str) for key in arguments):
        return ToolCallRequest(call_id, name, error=f"Error: arguments of '{name}' must be a JSON object.")
    return ToolCallRequest(call_id, name, arguments)


def tool_message(call_id: str | None, name: str, content: str) -> dict:
    """A tool-result message in OpenAI format (``tool_call_id`` is omitted for message-level errors)."""
    message = {"role": "tool", "name": name, "content": content}
    if call_id is not None:
        message["tool_call_id"] = call_id
    return message
