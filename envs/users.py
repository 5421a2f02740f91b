"""User simulators for dual-control tau2 episodes behind one interface: scripted (offline), hf (local model), openai.

A simulator sees the text dialogue and its own tool calls, never the agent's (as tau2's user): ``reset(task, rng)``
returns the user's first message after tau2's default agent greeting, ``respond(dialogue)`` the next one, where
``dialogue`` is the OpenAI-format list of messages so far, from the agent's side: ``assistant`` (the agent's text),
``user`` (the user's text, or its tool calls in ``tool_calls``) and ``tool`` (results of the user's calls).
A reply is a string, or a user message dict with ``tool_calls`` on the domain's user tools (``self.tools``, tau2
``Tool`` objects the env sets before ``reset``; empty where the user has none). A user ends the episode by
including tau2's ``###STOP###``, ``###TRANSFER###`` or ``###OUT-OF-SCOPE###``. Endpoint failures raise
``UserSimulatorError``; the env, not this module, runs the user's tool calls and grades.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from abc import ABC, abstractmethod
from typing import Any, NamedTuple

import numpy as np
from tau2.data_model.message import AssistantMessage, SystemMessage, ToolCall, ToolMessage, UserMessage
from tau2.data_model.tasks import StructuredUserInstructions, Task
from tau2.orchestrator.orchestrator import DEFAULT_FIRST_AGENT_MESSAGE
from tau2.user.base import OUT_OF_SCOPE, STOP, TRANSFER, UserState
from tau2.user.user_simulator import UserSimulator as Tau2UserSimulator

GREETING = DEFAULT_FIRST_AGENT_MESSAGE.content
STOP_TOKENS = (STOP, TRANSFER, OUT_OF_SCOPE)


class UserSimulatorError(RuntimeError):
    """The user simulator could not produce a message (e.g. its endpoint is unreachable).

    ``kind`` says what failed last: ``timeout``, ``connection``, ``server_error`` (5xx, 408, 429), ``client_error``
    (another 4xx: not retried) or ``invalid_reply`` (an answer that is not a chat message). ``episode_reason`` is the
    reason an episode that ends by it gets (the rollout worker reads it).
    """

    episode_reason = "user_error"

    def __init__(self, message: str, kind: str = "invalid_reply"):
        super().__init__(message)
        self.kind = kind


USAGE_KEYS = ("calls", "prompt_tokens", "completion_tokens")


class UserSimulator(ABC):
    """Plays the customer of one task at a time.

    ``usage`` counts this episode's simulator calls and their prompt and completion tokens (from the server's
    ``usage`` fields for an endpoint, counted locally for a local model, 0 for the scripted user).
    ``time_limit_s`` bounds one ``reset``/``respond`` call in seconds (None: no bound of its own).
    """

    tools: tuple = ()  # the domain's user tools (tau2 ``Tool``), set by the env
    time_limit_s: float | None = None

    def reset(self, task: Task, rng: np.random.Generator) -> str | dict:
        """Start playing ``task``; return the user's reply to tau2's default greeting."""
        self.task, self.rng = task, rng
        self.usage = dict.fromkeys(USAGE_KEYS, 0)
        return self.respond([{"role": "assistant", "content": GREETING}])

    def _count(self, prompt_tokens: int | None, completion_tokens: int | None) -> None:
        usage = self.__dict__.setdefault("usage", dict.fromkeys(USAGE_KEYS, 0))
        usage["calls"] += 1
        usage["prompt_tokens"] += int(prompt_tokens or 0)
        usage["completion_tokens"] += int(completion_tokens or 0)

    @abstractmethod
    def respond(self, dialogue: list[dict]) -> str | dict:
        """The user's next message given the dialogue so far (its last message is the agent's text, or the results
        of the user's own tool calls)."""


def make_user(kind: str = "scripted", **kwargs: Any) -> UserSimulator:
    """``kind`` is ``"scripted"``, ``"hf"`` or ``"openai"``; ``kwargs`` go to that simulator's constructor."""
    kinds = {"scripted": ScriptedUser, "hf": HFUser, "openai": OpenAIUser}
    if kind not in kinds:
        raise ValueError(f"Unknown user simulator {kind!r}; choose one of {', '.join(kinds)}.")
    return kinds[kind](**kwargs)


def scenario_prompt(task: Task, tools: tuple = ()) -> str:
    """tau2's user-simulator system prompt (its global guidelines plus the task scenario), as tau2 builds it; with
    user tools, tau2's guidelines for a user who acts."""
    return Tau2UserSimulator(tools=list(tools) or None, instructions=str(task.user_scenario)).system_prompt


# --------------------------------------------------------------------------------------------------- scripted

_DONE = re.compile(r"anything else|is there more|have a (nice|great|good) day|all set|completed|been (processed|done)", re.I)
_TRANSFER = re.compile(r"transfer(red|ring)? (you )?to a human|human agent", re.I)
_CONFIRM = re.compile(r"\b(confirm|proceed|shall i|should i|would you like|do you want|yes/no|\(yes\)|go ahead)\b", re.I)
_IDENTITY = re.compile(r"\b(name|zip|email|e-mail|user id|identify|identity|verify|authenticat\w*|account)\b", re.I)
_IDENTITY_BY_PHONE = re.compile(r"\bphone number\b", re.I)  # telecom accounts are found by phone number
_NEGATED = re.compile(r"(\bnot|n't|\bnever|\bno need to)\b[\w ]{0,12}$", re.I)  # "do not toggle ...", "don't reboot ..."
_PRONOUNS = ((r"\byou are\b", "I am"), (r"\byou're\b", "I'm"), (r"\byou were\b", "I was"), (r"\byourself\b", "myself"),
             (r"\byours\b", "mine"), (r"\byour\b", "my"), (r"\byou\b", "I"))


def first_person(text: str) -> str:
    """Turn tau2's second-person scenario text ("You received your order") into the user's voice."""
    for pattern, replacement in _PRONOUNS:
        text = re.sub(pattern, lambda m, r=replacement: r if m.group(0)[0].islower() else r[0].upper() + r[1:], text,
                      flags=re.I)
    return text


class ScriptedUser(UserSimulator):
    """A deterministic, offline customer driven by the task's structured instructions.

    Opens with the reason for calling; answers identity questions with its known info; says yes to
    confirmations; ends with ``###TRANSFER###`` when transferred and ``###STOP###`` when the agent wraps up or
    after ``max_turns`` replies. Anything else gets its reason for calling again. It does not follow the finer
    scenario conditions ("if the agent asks twice, ..."); use an LLM user for that.

    Where the domain has user tools (telecom), it does what the agent asks on its device: every user tool the
    agent's message names (``toggle_airplane_mode`` or ``toggle airplane mode``), unless negated ("do not ..."),
    is called once, with the JSON object that follows the name if there is one, else with the arguments of the
    task's next pending gold user action of that name (each gold action's once; after that, the last ones used),
    else with none (tools that need arguments are then not called). It then reports the results verbatim. It does
    not understand paraphrases ("turn off flight mode"); use an LLM user for that.
    """

    def __init__(self, max_turns: int = 30):
        self.max_turns = max_turns

    def reset(self, task: Task, rng: np.random.Generator) -> str | dict:
        instructions = task.user_scenario.instructions
        if isinstance(instructions, StructuredUserInstructions):
            self._reason = first_person(instructions.reason_for_call.strip())
            self._known = first_person((instructions.known_info or "").strip())
        else:  # free-text scenarios (e.g. the mock domain) carry no separate known info
            self._reason, self._known = first_person(str(instructions).strip()), ""
        criteria = task.evaluation_criteria
        self._pending = [a for a in (criteria.actions or []) if a.requestor == "user"] if criteria is not None else []
        self._used: dict[str, dict] = {}  # the last arguments each user tool was called with
        self._turns = 0
        return super().reset(task, rng)

    def respond(self, dialogue: list[dict]) -> str | dict:
        last = dialogue[-1] if dialogue else {}
        if last.get("role") == "tool":
            return _report(dialogue)
        self._turns += 1
        text = last.get("content") or ""
        if len(dialogue) <= 1:
            return f"Hi! {self._reason}"
        if self._turns > self.max_turns:
            return f"I have to go now. {STOP}"
        if _TRANSFER.search(text):
            return TRANSFER
        calls = self._requested_calls(text)
        if calls:
            return {"role": "user", "content": None, "tool_calls": calls}
        if _CONFIRM.search(text):
            return "Yes, please go ahead."
        if (_IDENTITY.search(text) or (self.tools and _IDENTITY_BY_PHONE.search(text))) and self._known:
            return self._known
        if _DONE.search(text):
            return f"No, that's all. Thank you! {STOP}"
        return self._reason

    def _requested_calls(self, text: str) -> list[dict]:
        """The user tool calls the agent's text asks for, in the order it names them."""
        found, taken = [], [False] * len(text)
        for tool in sorted(self.tools, key=lambda t: -len(t.name)):  # "toggle_data_saver_mode" before "toggle_data"
            pattern = rf"(?<![\w-])(?:{tool.name}|{tool.name.replace('_', ' ')})(?![\w-])"
            for match in re.finditer(pattern, text, re.I):
                if _NEGATED.search(text[:match.start()]):
                    continue
                if not any(taken[match.start():match.end()]):
                    taken[match.start():match.end()] = [True] * (match.end() - match.start())
                    found.append((match.start(), tool, _json_after(text, match.end())))
        calls = []
        for _, tool, arguments in sorted(found, key=lambda f: f[0]):
            gold = next((a for a in self._pending if a.name == tool.name and arguments in (None, a.arguments)), None)
            if arguments is None:
                arguments = gold.arguments if gold is not None else self._used.get(tool.name)
            required = [n for n, f in tool.params.model_fields.items() if f.is_required()]
            if arguments is None and required:
                continue
            call = {"type": "function", "function": {"name": tool.name, "arguments": arguments or {}}}
            if call not in calls:
                calls.append(call)
                self._used[tool.name] = arguments
                if gold is not None:
                    self._pending.remove(gold)
        return calls


def _json_after(text: str, start: int) -> dict | None:
    """A JSON object right after a tool's name ("... set_network_mode_preference with {"mode": "4g_5g_preferred"}")."""
    match = re.match(r"\s*(?:with|using|:|\()?\s*(?=\{)", text[start:])
    if match is None:
        return None
    try:
        value, _ = json.JSONDecoder().raw_decode(text, start + match.end())
    except json.JSONDecodeError:
        return None
    return value if isinstance(value, dict) else None


def _report(dialogue: list[dict]) -> str:
    """What the user tells the agent after its tool calls: each result, verbatim."""
    results = []
    for message in reversed(dialogue):
        if message.get("role") != "tool":
            break
        results.append(f"{message.get('name')}: {' '.join(str(message.get('content')).split())}")
    return "I did that. " + " ".join(reversed(results))


# --------------------------------------------------------------------------------------------------- hf


# A call in the transcript style: what a small model needs to see to answer as the customer, one line at a time.
TRANSCRIPT_EXAMPLE = (
    "Example call. Instructions for the customer: Your name is Tom Lee and your email is tom.lee@mail.com. "
    "You want to return the lamp you bought.\n"
    "Agent: Hi! How can I help you today?\n"
    "Customer: Hi, I want to return a lamp I bought.\n"
    "Agent: Can you tell me your email so I can find your account?\n"
    "Customer: Sure, it's tom.lee@mail.com.\n"
    "Agent: I will refund the lamp to your credit card. Do you confirm (yes/no)?\n"
    "Customer: Yes.\n"
    "Agent: Done, the return is processed. Is there anything else I can help you with?\n"
    f"Customer: No, thanks. Bye! {STOP}\n\n"
)
HF_STYLES = ("chat", "transcript")
_LOADED: dict[tuple, tuple[Any, Any]] = {}  # checkpoint -> (model, tokenizer), shared by every HFUser of a process
_LOAD_LOCK = threading.Lock()


def scenario_text(task: Task) -> str:
    """The task's scenario as one line of instructions to the customer (tau2's second-person wording)."""
    instructions = task.user_scenario.instructions
    if isinstance(instructions, StructuredUserInstructions):
        parts = [instructions.known_info, instructions.reason_for_call, instructions.unknown_info,
                 instructions.task_instructions]
    else:
        parts = [str(instructions)]
    return " ".join(" ".join(str(p).split()) for p in parts if p)


class HFUser(UserSimulator):
    """A local transformers causal LM playing the user.

    ``model`` is a checkpoint path (loaded once per process and shared by every HFUser of it) or a loaded model
    (then pass ``tokenizer``). Greedy unless ``temperature``. Two prompt styles:

    - ``"chat"`` (default): tau2's user guidelines and the task scenario as the system prompt, the dialogue with roles
      flipped (the agent speaks as ``user``), as tau2 does for its LLM user. Fits instruct models that can follow it.
      With user tools (telecom) they go to the chat template, and a reply is parsed for tool calls by TRL's
      ``parse_response`` (templates TRL knows; with others the reply stays text).
    - ``"transcript"``: a call transcript that the model continues by one ``Customer:`` line (a worked example call,
      then the scenario and the dialogue so far), with no chat template. A 135M instruct model (SmolLM2) given
      tau2's chat prompt answers as a customer-service bot; continuing a transcript it answers as the customer.

    With ``max_replies``, the user's ``max_replies``-th reply (its first message counts) ends with tau2's ``###STOP###``
    unless it already holds a stop token: the user gives up, so every episode ends within that budget even when the
    model never says the stop token itself.
    """

    def __init__(self, model: Any, tokenizer: Any = None, max_new_tokens: int = 128, temperature: float = 0.0,
                 device: str | None = None, style: str = "chat", max_replies: int | None = None, **model_kwargs: Any):
        import torch

        if style not in HF_STYLES:
            raise ValueError(f"Unknown HFUser style {style!r}; choose one of {', '.join(HF_STYLES)}.")
        if max_replies is not None and max_replies < 1:
            raise ValueError(f"max_replies must be >= 1, got {max_replies}")
        if isinstance(model, str):
            model, tokenizer = _load_shared(model, tokenizer, device, model_kwargs)
        elif device:
            model = model.to(device)
        if tokenizer is None:
            raise ValueError("HFUser needs a tokenizer when given a loaded model.")
        self.model, self.tokenizer = model, tokenizer
        self.max_new_tokens, self.temperature, self.style = max_new_tokens, temperature, style
        self.max_replies = max_replies
        self._torch = torch
        self.model.eval()
        self._parses_tool_calls = style == "chat" and _add_response_parser(tokenizer)

    def reset(self, task: Task, rng: np.random.Generator) -> str | dict:
        self._system = scenario_prompt(task, self.tools) if self.style == "chat" else scenario_text(task)
        self._seed = int(rng.integers(2**31))
        self._turns = 0
        return super().reset(task, rng)

    def respond(self, dialogue: list[dict]) -> str | dict:
        input_ids = self._chat_ids(dialogue) if self.style == "chat" else self._transcript_ids(dialogue)
        input_ids = input_ids.to(self.model.device)
        sampling = {"do_sample": True, "temperature": self.temperature} if self.temperature > 0 else {"do_sample": False}
        if self.style == "transcript":  # one line: the customer's turn ends at the line break
            sampling.update(stop_strings=["\n"], tokenizer=self.tokenizer)
        self._torch.manual_seed(self._seed + len(dialogue))
        with self._torch.no_grad():
            output = self.model.generate(input_ids, attention_mask=self._torch.ones_like(input_ids),
                                         max_new_tokens=self.max_new_tokens, pad_token_id=self._pad_id(), **sampling)
        new_ids = output[0, input_ids.shape[1]:].tolist()
        self._count(input_ids.shape[1], len(new_ids))
        if self._parses_tool_calls and self.tools:
            message = self._tool_calls(new_ids, input_ids[0].tolist())
            if message is not None:
                return message
        self._turns += 1  # replies to the agent count toward max_replies, tool calls do not
        reply = self.tokenizer.decode(new_ids, skip_special_tokens=True).strip()
        if self.style == "transcript":
            reply = reply.split("\n")[0].strip()
        if self.max_replies is not None and self._turns >= self.max_replies and not any(t in reply for t in STOP_TOKENS):
            reply = f"{reply} I have to go now. {STOP}".strip()
        # tau2 rejects an empty user message; a model that says nothing is read as a user who has nothing to add.
        return reply or "..."

    def _chat_ids(self, dialogue: list[dict]):
        messages = [{"role": "system", "content": self._system}, *map(_flip, dialogue)]
        if getattr(self.tokenizer, "chat_template", None):
            tools = [tool.openai_schema for tool in self.tools] or None
            return self.tokenizer.apply_chat_template(messages, tools=tools, add_generation_prompt=True,
                                                      return_tensors="pt", return_dict=True)["input_ids"]
        text = "\n".join(f"{m['role']}: {m['content']}" for m in messages) + "\nassistant:"
        return self.tokenizer(text, return_tensors="pt")["input_ids"]

    def _tool_calls(self, new_ids: list[int], prefix: list[int]) -> dict | None:
        from trl.chat_template_utils import parse_response

        parsed = parse_response(self.tokenizer, new_ids, prefix=prefix, tools=[t.openai_schema for t in self.tools])
        if not parsed.get("tool_calls"):
            return None
        return {"role": "user", "content": parsed.get("content") or None, "tool_calls": parsed["tool_calls"]}

    def _transcript_ids(self, dialogue: list[dict]):
        # Text only: the transcript style has no place for tool calls (the user's own calls are left out).
        lines = [f"{'Agent' if m['role'] == 'assistant' else 'Customer'}: {' '.join(str(m['content']).split())}"
                 for m in dialogue if m["role"] != "tool" and m.get("content")]
        text = (f"{TRANSCRIPT_EXAMPLE}Next call. Instructions for the customer: {self._system}\n"
                + "".join(f"{line}\n" for line in lines) + "Customer:")
        return self.tokenizer(text, return_tensors="pt", add_special_tokens=False)["input_ids"]

    def _pad_id(self) -> int | None:
        pad = self.tokenizer.pad_token_id
        return pad if pad is not None else self.tokenizer.eos_token_id


def _add_response_parser(tokenizer) -> bool:
    """Give the tokenizer TRL's response template for its chat template, if TRL knows it; whether it has one."""
    if getattr(tokenizer, "response_template", None) is None and getattr(tokenizer, "response_schema", None) is None:
        from trl.chat_template_utils import add_response_schema

        try:
            add_response_schema(tokenizer)
        except ValueError:
            return False  # a template TRL does not know: replies are text only
    return True


def _flip(message: dict) -> dict:
    """The user's view for a chat model that plays the user: the agent speaks as ``user``, the user as ``assistant``
    (with its tool calls); results of the user's calls stay ``tool``."""
    if message["role"] == "tool":
        return {"role": "tool", "tool_call_id": message.get("tool_call_id"), "name": message.get("name"),
                "content": message["content"]}
    if message["role"] == "assistant":
        return {"role": "user", "content": message["content"]}
    flipped = {"role": "assistant", "content": message.get("content") or ""}
    if message.get("tool_calls"):
        flipped["tool_calls"] = message["tool_calls"]
    return flipped


def _load_shared(path: str, tokenizer: Any, device: str | None, model_kwargs: dict) -> tuple[Any, Any]:
    """One copy of a checkpoint per process: a pool of envs (one HFUser each) must not load it once per env."""
    from transformers import AutoModelForCausalLM, AutoTokenizer

    key = (path, device, repr(sorted(model_kwargs.items())))
    with _LOAD_LOCK:
        if key not in _LOADED:
            model = AutoModelForCausalLM.from_pretrained(path, **model_kwargs)
            _LOADED[key] = (model.to(device) if device else model, AutoTokenizer.from_pretrained(path))
        model, loaded_tokenizer = _LOADED[key]
    return model, tokenizer or loaded_tokenizer


# --------------------------------------------------------------------------------------------------- openai


OPENAI_COMPATIBLE = ("openai", "hosted_vllm")  # litellm providers that POST to ``{api_base}/chat/completions``


class UserEndpoint(NamedTuple):
    """Where litellm sends a user-simulator request: the name in each request's ``"model"``, litellm's provider and
    the ``api_base`` (None: that provider's default)."""

    served_model: str
    provider: str
    api_base: str | None

    @property
    def url(self) -> str | None:
        """The URL the request is POSTed to, for OpenAI-compatible providers (None for others: litellm's own)."""
        if self.provider not in OPENAI_COMPATIBLE:
            return None
        import litellm

        base = (self.api_base or litellm.api_base or os.environ.get("OPENAI_BASE_URL")
                or os.environ.get("OPENAI_API_BASE") or "https://api.openai.com/v1")
        return f"{base.rstrip('/')}/chat/completions"


def litellm_route(model: str, provider: str | None = "openai") -> str:
    """The model string litellm is given: ``f"{provider}/{model}"``, or ``model`` itself when ``provider`` is None
    (``model`` is then a litellm route already, e.g. ``anthropic/claude-sonnet-4-5``)."""
    return model if provider is None else f"{provider}/{model}"


def resolve_endpoint(model: str, provider: str | None = "openai", api_base: str | None = None) -> UserEndpoint:
    """The endpoint and served model name litellm resolves ``litellm_route(model, provider)`` to, as it does at call
    time (``litellm.get_llm_provider``), without contacting anything. litellm strips exactly one provider prefix, so
    with a provider the served name is ``model`` verbatim. ValueError for a route litellm cannot place."""
    import litellm

    route, quiet = litellm_route(model, provider), litellm.suppress_debug_info
    litellm.suppress_debug_info = True  # no "Provider List" banner on stdout for a route it cannot place
    try:
        served, resolved, _, base = litellm.get_llm_provider(route, api_base=api_base)
    except Exception as e:  # litellm.BadRequestError: no known provider in the route
        raise ValueError(f"litellm cannot route user model {route!r}: give its provider (e.g. provider: openai for "
                         f"an OpenAI-compatible server)") from e
    finally:
        litellm.suppress_debug_info = quiet
    return UserEndpoint(served, resolved, base)


_SLOTS: dict[tuple[str, int], threading.BoundedSemaphore] = {}  # endpoint -> its in-flight cap, per process
_SLOTS_LOCK = threading.Lock()


def _slots(endpoint: str, n: int) -> threading.BoundedSemaphore:
    with _SLOTS_LOCK:
        return _SLOTS.setdefault((endpoint, n), threading.BoundedSemaphore(n))


def failure_kind(exc: BaseException) -> str:
    """What kind of failure a user-simulator call raised (see ``UserSimulatorError``). litellm reports a refused or
    dropped connection as a 500 ``InternalServerError``, so the exception's whole cause chain is read."""
    import httpx
    import openai

    if isinstance(exc, UserSimulatorError):
        return exc.kind
    chain, cause = [], exc
    while cause is not None and cause not in chain:
        chain.append(cause)
        cause = cause.__cause__ or cause.__context__
    if any(isinstance(c, openai.APITimeoutError | httpx.TimeoutException | TimeoutError) for c in chain):
        return "timeout"
    if any(isinstance(c, openai.APIConnectionError | httpx.TransportError | ConnectionError) for c in chain):
        return "connection"
    status = getattr(exc, "status_code", None)
    if isinstance(status, int) and status >= 400:
        return "server_error" if status >= 500 or status in (408, 429) else "client_error"
    return "invalid_reply"  # e.g. no choices, a non-assistant message, tool-call arguments that are not JSON


class OpenAIUser(UserSimulator):
    """tau2's own LLM ``UserSimulator`` against an OpenAI-compatible endpoint (a vLLM or ``transformers serve``
    server, OpenAI itself) or any provider litellm knows.

    ``model`` is the name the server serves, verbatim (what its ``/v1/models`` lists, e.g. ``openai/gpt-oss-120b``
    for ``vllm serve openai/gpt-oss-120b``); litellm is given the route ``f"{provider}/{model}"`` and strips exactly
    that one prefix, so each request asks ``api_base`` for ``model`` itself. ``provider=None``: ``model`` is already
    a litellm route (``anthropic/...``), for litellm's own routing. ``api_base=None``: the provider's default (for
    ``openai``: ``OPENAI_BASE_URL`` or api.openai.com). ``api_key=None``: ``"EMPTY"`` with an ``api_base`` (a local
    server takes any key), else litellm's own lookup (``OPENAI_API_KEY``, ...). ``resolve_endpoint`` tells, without a
    call, which URL and name a request goes to; ``self.endpoint`` holds it.

    Every episode of a batch runs in its own env thread, so their calls reach the server together (a server that
    batches them, ``transformers serve --continuous-batching`` or vLLM, answers them in one decode). At most
    ``max_in_flight`` calls per endpoint are open at once in this process; the others wait for a slot. Each attempt
    (the wait for a slot included) has ``timeout_s``; a timeout, a connection error, a 5xx/408/429 or an answer that
    is not a chat message is retried ``max_retries`` times with exponential backoff from ``backoff_s``; another 4xx
    is not. Then ``UserSimulatorError`` names the endpoint, every attempt's failure kind and the last error. So one
    call takes at most ``time_limit_s``. litellm's own retries are off, so the bound is ours. The default timeout
    fits a 135M model on a 2-core CPU server answering 8 episodes at once (``benchmarks/user_server_benchmark.py``).
    """

    def __init__(self, model: str, api_base: str | None, api_key: str | None = None, provider: str | None = "openai",
                 temperature: float = 0.0, max_retries: int = 2, timeout_s: float = 300.0, backoff_s: float = 0.5,
                 max_in_flight: int = 16, **llm_args: Any):
        if timeout_s <= 0 or max_retries < 0 or backoff_s < 0 or max_in_flight < 1:
            raise ValueError(f"OpenAIUser needs timeout_s > 0, max_retries >= 0, backoff_s >= 0 and max_in_flight >= 1"
                             f" (got {timeout_s}, {max_retries}, {backoff_s}, {max_in_flight})")
        self.api_base, self.max_retries, self.backoff_s, self.timeout_s = api_base, max_retries, backoff_s, timeout_s
        self.endpoint = resolve_endpoint(model, provider, api_base)  # a route litellm cannot place fails here
        self.model = litellm_route(model, provider)
        self.max_in_flight = max_in_flight
        self._slots = _slots(self.endpoint.url or self.model, max_in_flight)
        self.time_limit_s = (max_retries + 1) * timeout_s + sum(backoff_s * 2**i for i in range(max_retries))
        if api_key is None and api_base is not None:
            api_key = "EMPTY"
        keys = {"api_base": api_base, "api_key": api_key}
        self.llm_args = {**{k: v for k, v in keys.items() if v is not None}, "temperature": temperature,
                         "timeout": timeout_s, "num_retries": 0, "max_retries": 0, **llm_args}

    def reset(self, task: Task, rng: np.random.Generator) -> str | dict:
        # With user tools (telecom) tau2's simulator also switches to its tool-use guidelines.
        self._user = Tau2UserSimulator(tools=list(self.tools) or None, instructions=str(task.user_scenario),
                                       llm=self.model, llm_args=dict(self.llm_args))
        self._user.set_seed(int(rng.integers(2**31)))
        return super().reset(task, rng)

    def respond(self, dialogue: list[dict]) -> str | dict:
        history = [_tau2_message(m) for m in dialogue]
        state = UserState(system_messages=[SystemMessage(role="system", content=self._user.system_prompt)],
                          messages=history[:-1])
        failures: list[str] = []
        for attempt in range(self.max_retries + 1):
            try:
                message = self._attempt(history[-1], state)
            except Exception as exc:  # litellm raises its own hierarchy, tau2 asserts: any failure is the endpoint's
                kind, error = failure_kind(exc), exc
                failures.append(kind)
                if kind == "client_error" or attempt == self.max_retries:
                    break
                time.sleep(self.backoff_s * 2**attempt)
                continue
            if message.tool_calls:
                return {"role": "user", "content": message.content, "tool_calls": [
                    {"id": c.id, "type": "function", "function": {"name": c.name, "arguments": c.arguments}}
                    for c in message.tool_calls]}
            return message.content or "..."
        raise UserSimulatorError(
            f"user simulator endpoint {self.endpoint.url or self.api_base} (model {self.endpoint.served_model!r}, "
            f"litellm route {self.model!r}) failed after {len(failures)} attempt{'s' * (len(failures) > 1)} "
            f"({', '.join(failures)}): {type(error).__name__}: {' '.join(str(error).split())[:300]}", kind=kind,
        ) from error

    def _attempt(self, last, state: UserState):
        """One call within ``timeout_s``, the wait for an in-flight slot included; the server's usage is counted."""
        deadline = time.monotonic() + self.timeout_s
        if not self._slots.acquire(timeout=self.timeout_s):
            raise UserSimulatorError(f"no free request slot within {self.timeout_s:g} s ({self.max_in_flight} calls "
                                     f"in flight)", kind="timeout")
        try:
            self._user.llm_args["timeout"] = max(0.1, deadline - time.monotonic())
            message, _ = self._user.generate_next_message(last, state.model_copy(deep=True))
        finally:
            self._slots.release()
        usage = message.usage or {}
        self._count(usage.get("prompt_tokens"), usage.get("completion_tokens"))
        return message


def _tau2_message(message: dict):
    """A dialogue message (the user's view, OpenAI format) as the tau2 message its user simulator keeps."""
    if message["role"] == "assistant":
        return AssistantMessage(role="assistant", content=message["content"])
    if message["role"] == "tool":
        return ToolMessage(id=message.get("tool_call_id", ""), role="tool", content=message["content"], requestor="user")
    calls = [ToolCall(id=c.get("id", ""), name=c["function"]["name"], arguments=c["function"]["arguments"],
                      requestor="user") for c in message.get("tool_calls") or []]
    return UserMessage(role="user", content=message.get("content"), tool_calls=calls or None)
