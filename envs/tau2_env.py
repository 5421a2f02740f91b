"""``Tau2Env``: a tau2-bench domain (retail, airline, mock, telecom) as a dual-control Gymnasium environment.

One episode is one tau2 task: the agent talks to a user simulator and calls the domain's real tools on its
own fresh copy of the domain DB; in telecom the user also acts, through tau2's user-side tools on its own
device state. At the end tau2's own evaluator (``evaluate_simulation`` with ``EvaluationType.ALL``) grades the
recorded tau2 trajectory, user tool calls and environment assertions included. The env does not generate agent
turns, render, or support tasks that start mid-conversation.
"""

from __future__ import annotations

import json
import time
import uuid
from typing import Any

import gymnasium as gym
from gymnasium.error import ResetNeeded
from pydantic import ValidationError
from tau2.data_model.message import AssistantMessage, ToolCall, UserMessage
from tau2.data_model.simulation import SimulationRun, TerminationReason
from tau2.data_model.tasks import Task
from tau2.evaluator.evaluator import EvaluationType, evaluate_simulation
from tau2.evaluator.evaluator_action import ActionEvaluator
from tau2.user.base import OUT_OF_SCOPE, STOP, TRANSFER
from tau2.utils.utils import get_now

from envs.spaces import (
    EMPTY_MESSAGE,
    AssistantAction,
    ChatMessages,
    ParsedAction,
    ToolCallRequest,
    parse_action,
    tool_message,
)
from envs.tasks import domain_data, fresh_environment, get_task, grading_domain, split_ids
from envs.tool_exec import run_tool_call
from envs.users import GREETING, USAGE_KEYS, UserSimulator, UserSimulatorError, make_user

# Our termination reasons, and the tau2 reason each is graded under (tau2 folds all user tokens into USER_STOP
# and grades anything but an agent or user stop as 0).
TERMINATION_REASONS = {
    "agent_stop": TerminationReason.AGENT_STOP,
    "user_stop": TerminationReason.USER_STOP,
    "user_transfer": TerminationReason.USER_STOP,
    "user_out_of_scope": TerminationReason.USER_STOP,
    "max_turns": TerminationReason.MAX_STEPS,
}
_USER_TOKENS = ((STOP, "user_stop"), (TRANSFER, "user_transfer"), (OUT_OF_SCOPE, "user_out_of_scope"))
COUNTERS = ("turns", "tool_calls", "invalid_actions", "tool_errors", "user_tool_calls", "user_tool_errors")
USER_COUNTERS = tuple(f"user_{k}" for k in USAGE_KEYS)  # the simulator's ``usage``, in every info beside COUNTERS
REWARD_SHAPINGS = ("none", "actions")


class Tau2Env(gym.Env):
    """A tau2 domain and task split behind ``reset``/``step``.

    Args:
        domain: tau2 domain name (``"retail"``, ``"airline"``, ``"mock"`` or ``"telecom"``).
        split: task split from tau2's ``split_tasks.json`` (``"train"``, ``"test"``, ``"base"``), used when
            ``reset`` samples a task; ``options={"task_id": ...}`` may name any task of the domain.
        user: ``"scripted"``, ``"hf"``, ``"openai"`` or a ``UserSimulator`` instance; ``user_kwargs`` go to it.
        max_turns: agent actions per episode; the episode is truncated (reward 0, as tau2's max steps) after it.
        tool_timeout_s: time limit of a tool call that has to run isolated (see ``envs.tool_exec``).
        max_user_tool_calls: user tool calls per user turn (telecom); a reply that would go past it is not run,
            its text (or "...") goes to the agent, and it counts as one ``user_tool_errors``.
        reward_shaping: ``"none"``: the reward is tau2's (1 or 0). ``"actions"``: an episode tau2 scores 0 gets
            partial credit, ``action_credit`` times the fraction of the task's gold actions it matched by name and
            arguments (tau2's own action check, also for an episode cut at ``max_turns``); a pass stays 1.
        action_credit: the most an episode tau2 scores 0 can earn under ``reward_shaping="actions"``; below 1, so a
            pass always outranks every failure.

    Observations, actions and ``info`` follow the "Environment protocol" of the design doc: counters
    ``turns``, ``tool_calls``, ``invalid_actions``, ``tool_errors``, ``user_tool_calls``, ``user_tool_errors`` and
    the user simulator's ``user_calls``, ``user_prompt_tokens``, ``user_completion_tokens`` (what an LLM user costs)
    in every ``info``; on the final step ``termination_reason`` (a key of ``TERMINATION_REASONS``) and
    ``reward_info`` (tau2's ``RewardInfo``), ``task_reward`` (tau2's own reward, whatever the shaping) and
    ``gold_actions_matched`` / ``gold_actions`` (tau2's action check). The agent sees the user's text only, never its tool calls or
    their results, as in tau2.
    """

    metadata = {"render_modes": []}

    def __init__(self, domain: str = "retail", split: str = "train", user: str | UserSimulator = "scripted",
                 max_turns: int = 40, tool_timeout_s: float = 2.0, max_user_tool_calls: int = 10,
                 reward_shaping: str = "none", action_credit: float = 0.5, **user_kwargs: Any):
        if max_turns < 1:
            raise ValueError(f"max_turns must be >= 1, got {max_turns}")
        if reward_shaping not in REWARD_SHAPINGS:
            raise ValueError(f"reward_shaping must be one of {REWARD_SHAPINGS}, got {reward_shaping!r}")
        if not 0.0 <= action_credit < 1.0:
            raise ValueError(f"action_credit must be in [0, 1) so that a pass outranks any failure, got {action_credit}")
        self.reward_shaping, self.action_credit = reward_shaping, float(action_credit)
        if max_user_tool_calls < 0:
            raise ValueError(f"max_user_tool_calls must be >= 0, got {max_user_tool_calls}")
        self.domain, self.split, self.max_turns, self.tool_timeout_s = domain, split, max_turns, tool_timeout_s
        self.max_user_tool_calls = max_user_tool_calls
        self._data = domain_data(domain)
        self._task_ids = split_ids(domain, split)
        self._grading_domain = grading_domain(domain)
        self._tools_json = json.dumps(list(self._data.tool_schemas))
        self.user = user if isinstance(user, UserSimulator) else make_user(user, **user_kwargs)
        self.observation_space = ChatMessages()
        self.action_space = AssistantAction()
        self.simulation: SimulationRun | None = None
        self._done = True

    @property
    def user_time_limit_s(self) -> float | None:
        """Most seconds one ``reset``/``step`` may spend waiting on the user simulator (None: it sets no bound): its
        own bound per call, times the calls one user turn can make (one, plus a round per user tool call)."""
        limit = self.user.time_limit_s
        rounds = 1 + (self.max_user_tool_calls if self._data.has_user_tools else 0)
        return None if limit is None else limit * rounds

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._done = True  # until this reset succeeds (the user simulator may raise)
        options = options or {}
        if options.get("domain", self.domain) != self.domain:
            raise ValueError(f"Task row for domain {options['domain']!r} passed to a {self.domain!r} Tau2Env.")
        self.task = self._task(options)
        self._environment = fresh_environment(self.domain)
        initial = self.task.initial_state
        if initial is not None:
            self._environment.set_state(initial.initialization_data, initial.initialization_actions, [])
        self._dialogue = [{"role": "assistant", "content": GREETING}]
        self._trajectory = [AssistantMessage(role="assistant", content=GREETING)]
        self._counts = dict.fromkeys(COUNTERS, 0)
        self._start_time, self._start = get_now(), time.perf_counter()
        self.user.tools = self._data.user_tools
        first = self._user_turn(self.user.reset(self.task, self.np_random))
        self._done = False
        observation = [{"role": "system", "content": self._data.system_prompt}, {"role": "user", "content": first}]
        return observation, self._info()

    def _task(self, options: dict) -> Task:
        """``options["task"]`` (a tau2 ``Task``, its dict or JSON: any task, e.g. a synthesized one), else the task
        ``options["task_id"]`` names, else one of the split drawn with the env's RNG."""
        task = options.get("task")
        if isinstance(task, Task):
            return task
        if isinstance(task, str | bytes):
            return Task.model_validate_json(task)
        if isinstance(task, dict):
            return Task.model_validate(task)
        if task is not None:
            raise TypeError(f"options['task'] must be a tau2 Task, a dict or JSON, got {type(task).__name__}")
        task_id = options.get("task_id")
        if task_id is None:
            task_id = self._task_ids[int(self.np_random.integers(len(self._task_ids)))]
        return get_task(self.domain, str(task_id))

    def step(self, action: Any):
        if self._done:
            raise ResetNeeded("Tau2Env: the episode is over (or never started); call reset() before step().")
        self._counts["turns"] += 1
        parsed = parse_action(action, call_id_prefix=f"call_{self._counts['turns']}")
        reason = None
        if parsed.error:
            self._counts["invalid_actions"] += 1
            observation = [tool_message(None, "invalid_action", parsed.error)]
        elif parsed.tool_calls:
            observation = self._run_tools(parsed)
            reason = "agent_stop" if parsed.has_text and STOP in parsed.content else None
        else:
            observation, reason = self._talk(parsed.content)
        if reason is None and self._counts["turns"] >= self.max_turns:
            return self._finish(observation, "max_turns")
        if reason is not None:
            return self._finish(observation, reason)
        return observation, 0.0, False, False, self._info()

    # ------------------------------------------------------------------------------------------ handlers

    def _talk(self, content: str) -> tuple[list[dict], str | None]:
        """A text reply: the agent's stop token ends the episode, otherwise the user simulator answers."""
        self._trajectory.append(AssistantMessage(role="assistant", content=content))
        if STOP in content:
            return [], "agent_stop"
        self._dialogue.append({"role": "assistant", "content": content})
        try:
            reply = self._user_turn(self.user.respond(self._user_view()))
        except Exception:  # e.g. UserSimulatorError: the episode cannot go on consistently
            self._done = True
            raise
        reason = next((name for token, name in _USER_TOKENS if token in reply), None)
        return [{"role": "user", "content": reply}], reason

    def _user_view(self) -> list[dict]:
        return [dict(m) for m in self._dialogue]

    def _user_turn(self, reply: Any) -> str:
        """Run the user's tool calls until it replies in text; record the text and return it (for the agent)."""
        budget, round_ = self.max_user_tool_calls, 0
        while True:
            if not isinstance(reply, str | dict):
                raise UserSimulatorError(f"the user simulator returned a {type(reply).__name__}, not a str or a message dict")
            parsed = parse_action(reply, f"user_{self._counts['turns']}_{round_}", role="user")
            if parsed.error not in (None, EMPTY_MESSAGE):
                raise UserSimulatorError(f"the user simulator's reply is not a user message: {parsed.error}")
            if not parsed.tool_calls:
                break
            # Past the budget, or a domain whose user has no tools (whose calls tau2 could still replay as gold
            # actions): nothing runs, the text (if any) goes on.
            if len(parsed.tool_calls) > budget or not self._data.has_user_tools:
                self._counts["user_tool_errors"] += 1
                break
            budget -= len(parsed.tool_calls)
            self._run_user_tools(parsed)
            reply, round_ = self.user.respond(self._user_view()), round_ + 1
        text = (parsed.content or "").strip() or "..."  # tau2 rejects an empty user message
        self._dialogue.append({"role": "user", "content": text})
        self._trajectory.append(UserMessage(role="user", content=text))
        return text

    def _run_user_tools(self, parsed: ParsedAction) -> None:
        """The user's tool calls on its side of the environment; the results go to the user only."""
        self._dialogue.append({"role": "user", "content": parsed.content, "tool_calls": [
            {"id": r.id, "type": "function", "function": {"name": r.name, "arguments": r.arguments}}
            for r in parsed.tool_calls]})
        shown, outcomes = self._execute(parsed, "user")
        self._dialogue.extend(shown)
        self._counts["user_tool_calls"] += len(outcomes)
        self._counts["user_tool_errors"] += sum(status != "ok" or error for status, error in outcomes)

    def _run_tools(self, parsed: ParsedAction) -> list[dict]:
        """The agent's tool calls; their results are its observation."""
        shown, outcomes = self._execute(parsed, "assistant")
        for request, (status, error) in zip(parsed.tool_calls, outcomes, strict=True):
            self._counts["tool_calls"] += 1
            self._counts["invalid_actions"] += int(status != "ok" or self._bad_arguments(request))
            self._counts["tool_errors"] += int(error)
        return shown

    def _execute(self, parsed: ParsedAction, requestor: str) -> tuple[list[dict], list[tuple[str, bool]]]:
        """Run each tool call of ``parsed`` on the tau2 environment as ``requestor``; record the ones tau2 can replay.

        Returns the tool messages for the caller and each call's ``(status, error)``: status ``"malformed"`` (it never
        reached tau2, so it is not part of the tau2 trajectory) or ``run_tool_call``'s, error tau2's flag.
        """
        shown, outcomes, calls, results = [], [], [], []
        for request in parsed.tool_calls:
            if request.error:
                shown.append(tool_message(request.id, request.name or "invalid_tool_call", request.error))
                outcomes.append(("malformed", True))
                continue
            call = ToolCall(id=request.id, name=request.name, arguments=request.arguments, requestor=requestor)
            message, status = run_tool_call(self._environment, call, self.tool_timeout_s)
            if status != "timeout":  # a call that hung would hang tau2's replay of the trajectory too
                calls.append(call)
                results.append(message)
            shown.append(tool_message(call.id, call.name, message.content or ""))
            outcomes.append((status, message.error))
        if requestor == "assistant" and (calls or parsed.has_text):
            self._trajectory.append(AssistantMessage(role="assistant", content=parsed.content, tool_calls=calls or None))
        elif calls:  # a user message with tool calls carries text only if it has some, as tau2 records it
            self._trajectory.append(UserMessage(role="user", content=parsed.content if parsed.has_text else None,
                                                tool_calls=calls))
        self._trajectory.extend(results)
        return shown, outcomes

    def _bad_arguments(self, request: ToolCallRequest) -> bool:
        """Unknown tool, or arguments missing, extra or of the wrong type for the tool's signature."""
        params = self._data.tool_params.get(request.name)
        if params is None or set(request.arguments) - set(params.model_fields):
            return True
        try:
            params.model_validate(request.arguments)
        except ValidationError:
            return True
        return False

    # ------------------------------------------------------------------------------------------ ending

    def _finish(self, observation: list[dict], reason: str):
        self._done = True
        self.simulation = SimulationRun(
            id=str(uuid.uuid4()), task_id=self.task.id, start_time=self._start_time, end_time=get_now(),
            duration=time.perf_counter() - self._start, termination_reason=TERMINATION_REASONS[reason],
            messages=self._trajectory,
        )
        reward_info = self._grade(self.simulation)
        matched, gold = self._gold_actions_matched()
        tau2_reward = float(reward_info["reward"])
        info = {**self._info(), "termination_reason": reason, "reward_info": reward_info, "task_reward": tau2_reward,
                "gold_actions_matched": matched, "gold_actions": gold}
        reward = tau2_reward
        if self.reward_shaping == "actions" and tau2_reward < 1.0:
            reward = self.action_credit * matched / gold if gold else 0.0
        truncated = reason == "max_turns"
        return observation, reward, not truncated, truncated, info

    def _gold_actions_matched(self) -> tuple[int, int]:
        """How many of the task's gold actions the trajectory made (tau2's ``ActionEvaluator`` check: name and
        compared arguments), out of how many. Run on every ending, since tau2's grade skips it past max steps."""
        criteria = self.task.evaluation_criteria
        gold = list(criteria.actions or []) if criteria is not None else []
        if not gold:
            return 0, 0
        checks = ActionEvaluator.evaluate_actions(self._trajectory, gold)
        return sum(bool(c.action_match) for c in checks), len(gold)

    def _grade(self, simulation: SimulationRun) -> dict:
        """tau2's programmatic grade of the episode; a trajectory tau2 cannot replay scores 0 with the reason."""
        try:
            result = evaluate_simulation(simulation, self.task, EvaluationType.ALL, solo_mode=False,
                                         domain=self._grading_domain)
        except Exception as exc:  # e.g. a tool that raised past tau2's handling raises again on replay
            return {"reward": 0.0, "error": f"tau2 could not grade this trajectory: {type(exc).__name__}: {exc}"}
        simulation.reward_info = result
        return result.model_dump(mode="json")

    def _info(self) -> dict:
        # A new copy per call (callers keep infos); parsing cached JSON is ~5x faster than deepcopy here.
        usage = getattr(self.user, "usage", None) or {}
        user = {name: int(usage.get(k, 0)) for name, k in zip(USER_COUNTERS, USAGE_KEYS, strict=True)}
        return {"task_id": self.task.id, "tools": json.loads(self._tools_json), **self._counts, **user}
