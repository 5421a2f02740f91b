"""A scripted agent that solves a tau2 task from its gold actions: a test fixture and a sanity baseline.

It asks the user to identify themselves, runs the gold tool calls in order on the real environment (asking
for confirmation before each write, as tau2's policies require; in telecom, asking the user to perform each
gold user action on their phone, by tool name and arguments), and ends with a message that states the task's
``communicate_info`` and tau2's stop token. It reads nothing from the observations: it shows what a
perfect agent scores, not how to find the gold actions.
"""

from __future__ import annotations

import json
from typing import Any

from tau2.data_model.tasks import Task
from tau2.environment.toolkit import ToolType
from tau2.user.base import STOP

from envs.tasks import domain_data

IDENTIFY = "Before I can help, could you please tell me your name and zip code, or your email, so I can verify your identity?"
IDENTIFY_BY_PHONE = "Before I can help, could you please tell me your name and phone number so I can find your account?"


class OracleAgent:
    """``act(observation, info) -> action`` following the gold actions of ``task``."""

    def __init__(self, task: Task, domain: str | None = None):
        # Structured tau2 scenarios name their domain; free-text ones (mock) need ``domain`` passed.
        domain = domain or getattr(task.user_scenario.instructions, "domain", None) or "retail"
        self.task = task
        data = domain_data(domain)
        self._plan = _plan(task, data.tool_types, data.has_user_tools)
        self._step = 0

    def act(self, observation: list[dict] | None = None, info: dict | None = None) -> dict:
        if self._step >= len(self._plan):
            raise RuntimeError(f"OracleAgent for task {self.task.id!r} has already sent its final message.")
        self._step += 1
        return self._plan[self._step - 1]

    def __len__(self) -> int:
        return len(self._plan)


def final_message(task: Task) -> str:
    """The closing message: every ``communicate_info`` string verbatim, then the stop token."""
    criteria = task.evaluation_criteria
    facts = list(criteria.communicate_info or []) if criteria is not None else []
    summary = f" Here is what you asked about: {'; '.join(facts)}." if facts else ""
    return f"Your request has been handled.{summary} {STOP}"


def _plan(task: Task, tool_types: dict[str, ToolType], user_acts: bool) -> list[dict]:
    criteria = task.evaluation_criteria
    actions = (criteria.actions or []) if criteria is not None else []
    plan = [_text(IDENTIFY_BY_PHONE if user_acts else IDENTIFY)]
    for i, action in enumerate(actions):
        if action.requestor == "user":
            plan.append(_text(user_request(action.name, action.arguments)))
            continue
        if tool_types.get(action.name) is ToolType.WRITE:
            plan.append(_text(f"I am going to run {action.name} with {json.dumps(action.arguments)}. "
                              "Do you confirm (yes/no)?"))
        plan.append(_call(f"oracle_{i}", action.name, action.arguments))
    plan.append(_text(final_message(task)))
    return plan


def user_request(name: str, arguments: dict) -> str:
    """Asking the user to run one of their tools, in the form ``envs.users.ScriptedUser`` acts on."""
    return f"Please do this on your phone: {name} with {json.dumps(arguments)}. Then tell me what you see."


def _text(content: str) -> dict:
    return {"role": "assistant", "content": content}


def _call(call_id: str, name: str, arguments: dict[str, Any]) -> dict:
    function = {"name": name, "arguments": json.dumps(arguments)}
    return {"role": "assistant", "content": None, "tool_calls": [{"id": call_id, "type": "function", "function": function}]}
