"""Token-in, token-out chat rendering: prompt ids at reset, observation suffix ids after each action, and parsing of
sampled ids into an assistant action.

Sampled ids are never decoded and re-encoded into the history. An observation is rendered as the chat-template
suffix that follows an assistant turn: render `[stub user, stub assistant]` and `[... + new messages]` and keep the
ids after the stub's end-of-turn token (the same trick as TRL's tool loop, generalized to user and system messages);
only the text after that token is tokenized, where a check against the whole rendering allows it.
This needs a prefix-preserving template; templates that are not (Qwen3 thinking, gpt-oss) are swapped for TRL's
training template. Parsing goes through `trl.chat_template_utils.parse_response` with the tokenizer's response
template, set by `add_response_schema` for the known families; a template with no parser, or one that drops tool
calls when rendering, is refused unless plain-text actions are asked for. Nothing here generates or steps an env.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from trl.chat_template_utils import (
    add_response_schema,
    get_training_chat_template,
    is_chat_template_prefix_preserving,
    parse_response,
    supports_tool_calling,
)

_STUB_USER = {"role": "user", "content": "stub"}


@dataclass
class _Stub:
    message: dict  # the stub assistant turn
    ids: list[int]  # `[stub user, message]` rendered
    close: int  # the index of its last end-of-turn token
    text: str  # its text before that token


class RenderError(ValueError):
    """The chat template cannot render an observation as a suffix of the episode so far."""


class ToolFormatError(ValueError):
    """The checkpoint's chat template cannot carry tool calls, and plain-text actions were not asked for."""


class ChatRenderer:
    """Renders and parses chat turns as token ids for one tokenizer (and its chat template).

    `action_format="tools"` (the default) needs a template that renders tool calls and a response parser for it;
    `"text"` renders prompts without tools and takes every sampled turn as plain text.
    """

    def __init__(self, tokenizer, end_of_turn_ids: list[int], chat_template_kwargs: dict | None = None,
                 action_format: str = "tools"):
        self.tokenizer = tokenizer
        self.end_of_turn_ids = list(end_of_turn_ids)
        self.kwargs = dict(chat_template_kwargs or {})
        self.text_actions = action_format == "text"
        if not self.text_actions:
            check_tool_template(tokenizer)
        self.chat_template = None if is_chat_template_prefix_preserving(tokenizer) else get_training_chat_template(tokenizer)
        self._stubs: dict[tuple, _Stub] = {}  # observation_ids' stub renderings, by tools and tool names
        # per stub and first observation role: the closer's token if the text after it tokenizes alone, else False
        self._closers: dict[tuple, str | bool] = {}
        self._end_texts = [t for t in self.tokenizer.convert_ids_to_tokens(self.end_of_turn_ids) if t]
        self._prompt_ids: dict[str, list[int]] = {}  # assistant_ids' generation prompts, by tools

    def _render(self, messages: list[dict], tools: list[dict] | None, add_generation_prompt: bool, tokenize: bool):
        return self.tokenizer.apply_chat_template(
            messages,
            # `or None`: some templates render tool boilerplate for tools=[]
            tools=None if self.text_actions else tools or None,
            chat_template=self.chat_template,
            add_generation_prompt=add_generation_prompt,
            tokenize=tokenize,
            return_dict=False,
            **self.kwargs,
        )

    def _ids(self, messages: list[dict], tools: list[dict] | None, add_generation_prompt: bool) -> list[int]:
        ids = self._render(messages, tools, add_generation_prompt, tokenize=True)
        return list(ids["input_ids"] if isinstance(ids, dict) else ids)

    def prompt_ids(self, messages: list[dict], tools: list[dict] | None) -> list[int]:
        """The first prompt: the reset observation rendered with the tools and the generation prompt."""
        return self._ids(messages, tools, add_generation_prompt=True)

    def observation_ids(self, messages: list[dict], tools: list[dict] | None) -> tuple[int, list[int]]:
        """`(end_of_turn_id, suffix_ids)` for observation `messages` following an assistant turn.

        `end_of_turn_id` is the token that closes an earlier assistant turn in this template (the caller appends it
        when the sampled turn was cut before emitting one); `suffix_ids` follow it, generation prompt included.
        """
        names = [m.get("name") or "tool" for m in messages if m.get("role") == "tool"]
        key = (json.dumps(tools, sort_keys=True, default=str), tuple(names))  # the stub depends on nothing else
        if (stub := self._stubs.get(key)) is None:  # rendering the tools is most of a render's time
            stub = self._stubs[key] = self._stub(names, tools)
        full_messages = [_STUB_USER, stub.message, *messages]
        # Tokenizing the tools' part again was most of a render's time, so the text after the closer is tokenized
        # alone. That is checked once per stub and first role against the whole rendering's ids: the characters at
        # the cut are the template's, so a tokenizer that merges or strips across the closer fails it for good.
        check = (key, messages[0].get("role") if messages else None)
        closer = self._closers.get(check)  # None: not checked yet; False: tokenize the whole rendering
        text = None if closer is False else self._render(full_messages, tools, add_generation_prompt=True,
                                                         tokenize=False)
        if closer and _extends(text, stub.text, closer):
            return self.tokenizer.convert_tokens_to_ids(closer), self._encode(text[len(stub.text) + len(closer) :])
        full = self._ids(full_messages, tools, add_generation_prompt=True)
        # Compare up to the closer, not through it: gpt-oss closes the last assistant turn with <|return|> (what
        # the policy samples) but an earlier one with <|end|>. The sampled closer stays in the history.
        if full[: stub.close] != stub.ids[: stub.close]:
            raise RenderError("the chat template is not prefix-preserving for this observation")
        if closer is None:
            closer = self.tokenizer.convert_ids_to_tokens(full[stub.close])
            alone = _extends(text, stub.text, closer) and self._encode(
                text[len(stub.text) + len(closer) :]) == full[stub.close + 1 :]
            self._closers[check] = closer if alone else False
        return full[stub.close], full[stub.close + 1 :]

    def _encode(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    def _stub(self, names: list[str], tools: list[dict] | None) -> _Stub:
        """The `[stub user, stub assistant]` rendering that an observation's rendering extends."""
        message = {"role": "assistant", "content": "" if names else "stub"}
        if names:  # some templates (gpt-oss) derive a tool response's header from the preceding call
            message["tool_calls"] = [{"type": "function", "function": {"name": n, "arguments": {}}} for n in names]
        ids = self._ids([_STUB_USER, message], tools, add_generation_prompt=False)
        ends = [i for i, t in enumerate(ids) if t in self.end_of_turn_ids]
        if not ends:
            raise RenderError("the chat template closes an assistant turn with none of the end-of-turn tokens")
        text = self._render([_STUB_USER, message], tools, add_generation_prompt=False, tokenize=False)
        cut = max((text.rfind(t) for t in self._end_texts), default=-1)  # where the ids' closer is, if they agree
        return _Stub(message, ids, ends[-1], text[: max(cut, 0)])

    def assistant_ids(self, message: dict, tools: list[dict] | None) -> list[int]:
        """The ids the policy would sample for assistant `message`: its rendering after the generation prompt,
        through its end-of-turn token (what an expert turn adds to an episode in place of sampled ids)."""
        message = {**message, "tool_calls": [_dict_arguments(c) for c in message.get("tool_calls") or []] or None}
        if message["tool_calls"] is None:
            message.pop("tool_calls")
        key = json.dumps(tools, sort_keys=True, default=str)
        if (prompt := self._prompt_ids.get(key)) is None:  # the tools' rendering: the same for every turn
            prompt = self._prompt_ids[key] = self._ids([_STUB_USER], tools, add_generation_prompt=True)
        full = self._ids([_STUB_USER, message], tools, add_generation_prompt=False)
        if full[: len(prompt)] != prompt:
            raise RenderError("the chat template renders an assistant turn that does not extend its generation prompt")
        reply = full[len(prompt) :]
        end = next((i for i, t in enumerate(reply) if t in self.end_of_turn_ids), None)
        if end is None:
            raise RenderError("the chat template closes an assistant turn with none of the end-of-turn tokens")
        return reply[: end + 1]

    def parse(self, ids: list[int], prefix: list[int], tools: list[dict] | None) -> dict[str, Any]:
        """Sampled `ids` (after `prefix`) as an assistant message; unparsable tool calls come back as plain text.

        The parser is given the prefix from its last end-of-turn token on: the open turn, whose header (and whatever
        the template pre-writes there) is what it reads the prefix for. The whole episode was decoded for nothing,
        13 ms a reply at 8K tokens, a tenth of a rollout round of the default job."""
        if self.text_actions:
            return {"role": "assistant", "content": self.tokenizer.decode(ids, skip_special_tokens=True)}
        start = next((i + 1 for i in range(len(prefix) - 1, -1, -1) if prefix[i] in self.end_of_turn_ids), 0)
        message = parse_response(self.tokenizer, ids, prefix=prefix[start:], tools=tools or None)
        message = {"role": "assistant", **message}
        if not message.get("tool_calls"):
            message.pop("tool_calls", None)
        return message


def check_tool_template(tokenizer) -> None:
    """Give `tokenizer` TRL's response parser for its template; raise ToolFormatError when the template has none or
    drops tool calls when rendering (an agent could then never call a tool, and every episode would score 0)."""
    name = getattr(tokenizer, "name_or_path", "") or type(tokenizer).__name__
    template = tokenizer.chat_template
    if not isinstance(template, str) or not template.strip():
        problem = "it has no chat template"
    elif not supports_tool_calling(tokenizer):
        problem = "its chat template does not render tool calls and tool results"
    elif getattr(tokenizer, "response_template", None) is None and getattr(tokenizer, "response_schema", None) is None:
        try:
            add_response_schema(tokenizer)
            return
        except ValueError:
            first_line = template.strip().splitlines()[0][:60]
            problem = f"TRL has no tool-call parser for its chat template (it starts {first_line!r})"
    else:
        return
    raise ToolFormatError(
        f"checkpoint {name!r} cannot call tools: {problem}; use a checkpoint whose template TRL parses (Qwen2.5/Qwen3, "
        "Llama 3.1/3.2, gpt-oss, GLM-4.5, ...: trl.chat_template_utils.add_response_schema) or set a response "
        "parser on its tokenizer, or pass --action_format text to run with plain-text actions and no tools"
    )


def _extends(text: str, stub_text: str, closer: str) -> bool:
    """Whether an observation's rendered `text` is the stub's text, then `closer`."""
    return text.startswith(stub_text) and text.startswith(closer, len(stub_text))


def _dict_arguments(call: dict) -> dict:
    """A tool call whose JSON-string arguments are decoded: templates render `arguments | tojson`."""
    function = dict(call.get("function", call))
    if isinstance(function.get("arguments"), str):
        function["arguments"] = json.loads(function["arguments"])
    return {**call, "function": function} if "function" in call else function
