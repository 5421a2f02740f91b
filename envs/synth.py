"""Synthesized tau2 retail tasks: built from tau2's own retail DB and policy, each verified by tau2's grader.

A candidate task is a blueprint, a customer and that customer's orders. The blueprint is the list of writes of one
tau2 retail train task (``[]`` for an information request), so the intent mix follows tau2's train split. The gold
actions are computed from the DB under tau2's retail policy: which orders are pending or delivered, which variants
are available, which payment method can pay. The user scenario is tau2's structured format (reason for call, known
info, unknown info), so the scripted, HF and OpenAI users play it unchanged. A candidate is kept only if
``verify`` passes: through ``Tau2Env`` and tau2's evaluator, the oracle agent scores 1.0 with no tool error, an
agent that stops at once scores 0, and the oracle with one gold write's arguments changed scores 0.

Customers are split by a stable hash of their user id, the same for every seed: ``synth-train`` and ``synth-test``
never share a customer (so never an order), neither uses a customer of tau2's test split, and ``synth-test`` uses
no customer of any tau2 task. Candidate ``i`` of a split and seed is a pure function of ``(split, seed, i)``, so
``synth-train-0-17`` names the same task in every process. Airline, telecom and wording that needs an LLM user
(conditional requests, changes of mind) are left out.

    python -m envs.synth --split synth-train -n 1000 --seed 0      # acceptance, rejections, intent mix
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import re
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from tau2.data_model.tasks import (
    Action,
    Description,
    EvaluationCriteria,
    StructuredUserInstructions,
    Task,
    UserScenario,
)
from tau2.environment.toolkit import ToolType
from tau2.user.base import STOP

from envs.oracle import OracleAgent
from envs.tasks import domain_data, get_task, split_ids
from envs.tau2_env import Tau2Env

DOMAIN = "retail"
SPLITS = ("synth-train", "synth-test")
INFO = "information"  # the intent of a blueprint without writes
TEST_SHARE = 5  # one customer in TEST_SHARE (of those in no tau2 task) is a synth-test customer
CUSTOMER_TRIES = 40  # customers tried for one candidate's blueprint before it is rejected as unfit
_ID = re.compile(r"^(synth-train|synth-test)-(\d+)-(\d+)$")
_PERSONAS = ("You are polite and brief.", "You are in a hurry.", "You are friendly and patient.",
             "You are direct and to the point.", "You are a little anxious and want the details confirmed.")


# ------------------------------------------------------------------------------------------ customers


@functools.cache
def tau2_customers(split: str) -> frozenset[str]:
    """User ids a tau2 retail split's tasks touch: gold ``user_id`` arguments, owners of gold ``order_id`` arguments,
    and the users the gold ``find_user_id_*`` calls find."""
    db = domain_data(DOMAIN).pristine_db
    by_email = {u.email.lower(): uid for uid, u in db.users.items()}
    by_name_zip = {(u.name.first_name.lower(), u.name.last_name.lower(), u.address.zip): uid
                   for uid, u in db.users.items()}
    found = set()
    for task_id in split_ids(DOMAIN, split):
        criteria = get_task(DOMAIN, task_id).evaluation_criteria
        for action in (criteria.actions or []) if criteria else []:
            a = action.arguments
            if "user_id" in a:
                found.add(a["user_id"])
            if a.get("order_id") in db.orders:
                found.add(db.orders[a["order_id"]].user_id)
            if action.name == "find_user_id_by_email":
                found.add(by_email.get(str(a.get("email", "")).lower()))
            if action.name == "find_user_id_by_name_zip":
                key = (str(a.get("first_name", "")).lower(), str(a.get("last_name", "")).lower(), a.get("zip"))
                found.add(by_name_zip.get(key))
    return frozenset(found - {None})


def _test_bucket(user_id: str) -> bool:
    return int(hashlib.sha256(user_id.encode()).hexdigest()[:8], 16) % TEST_SHARE == 0


@functools.cache
def customer_pool(split: str) -> tuple[str, ...]:
    """The customers a synthesized split draws from (sorted user ids; disjoint between the two splits)."""
    _check_split(split)
    users = domain_data(DOMAIN).pristine_db.users
    in_tau2 = tau2_customers("test") | tau2_customers("train")
    test_pool = {u for u in users if u not in in_tau2 and _test_bucket(u)}
    if split == "synth-test":
        return tuple(sorted(test_pool))
    return tuple(sorted(set(users) - test_pool - tau2_customers("test")))


# ------------------------------------------------------------------------------------------ blueprints


@functools.cache
def blueprints() -> tuple[tuple[str, ...], ...]:
    """Each tau2 retail train task's writes, in order (empty: an information request)."""
    data = domain_data(DOMAIN)
    out = []
    for task_id in split_ids(DOMAIN, "train"):
        criteria = data.tasks[task_id].evaluation_criteria
        actions = (criteria.actions or []) if criteria else []
        out.append(tuple(a.name for a in actions if data.tool_types.get(a.name) is ToolType.WRITE))
    return tuple(out)


def intents(writes: tuple[str, ...] | list[str]) -> frozenset[str]:
    """The intent kinds of a list of writes: the write tools' names, or ``INFO`` for none."""
    return frozenset(writes) or frozenset({INFO})


def intent_mix(write_lists) -> dict[str, float]:
    """Share of tasks holding each intent kind (a task with two kinds counts for both)."""
    lists = list(write_lists)
    counts = Counter(k for writes in lists for k in intents(writes))
    return {k: counts[k] / len(lists) for k in sorted(counts)}


def gold_writes(task: Task) -> tuple[str, ...]:
    tool_types = domain_data(DOMAIN).tool_types
    return tuple(a.name for a in task.evaluation_criteria.actions or [] if tool_types.get(a.name) is ToolType.WRITE)


# ------------------------------------------------------------------------------------------ one intent


@dataclass
class Plan:
    """What a candidate has gathered so far: gold actions, request sentences, facts to communicate."""

    user: object
    rng: np.random.Generator
    pool_split: str
    used_orders: set = field(default_factory=set)
    reads: list = field(default_factory=list)  # (name, arguments) before the writes' own reads
    steps: list = field(default_factory=list)  # (name, arguments) per intent, reads then write
    requests: list = field(default_factory=list)
    communicate: list = field(default_factory=list)
    gift_card_spent: float = 0.0

    def order(self, status: str, accept: Callable = lambda o: True):
        """A not yet used order of the user with exactly ``status`` that ``accept`` takes, chosen at random."""
        db = domain_data(DOMAIN).pristine_db
        ids = [o for o in self.user.orders if o not in self.used_orders and db.orders[o].status == status
               and accept(db.orders[o])]
        if not ids:
            return None
        order = db.orders[ids[int(self.rng.integers(len(ids)))]]
        self.used_orders.add(order.order_id)
        return order

    def need_user_details(self) -> None:
        read = ("get_user_details", {"user_id": self.user.user_id})
        if read not in self.reads:
            self.reads.append(read)


def _pick(rng, items):
    return items[int(rng.integers(len(items)))]


def _address_text(a) -> str:
    line2 = f", {a.address2}" if a.address2 else ""
    return f"{a.address1}{line2}, {a.city}, {a.state} {a.zip}, {a.country}"


def _address_args(a) -> dict:
    return {"address1": a.address1, "address2": a.address2, "city": a.city, "state": a.state,
            "country": a.country, "zip": a.zip}


def _new_address(plan: Plan):
    """Another customer's address of the same pool (never the user's own)."""
    db = domain_data(DOMAIN).pristine_db
    pool = customer_pool(plan.pool_split)
    for _ in range(10):
        other = db.users[_pick(plan.rng, pool)].address
        if other != plan.user.address:
            return other
    return None


def _gift_card(user):
    cards = [p for p in user.payment_methods.values() if p.source == "gift_card"]
    return cards[0] if len(cards) == 1 else None


def _refund_method(plan: Plan, order, difference: float):
    """(payment method id, how the user says it): the order's original method or the user's one gift card, where it
    can pay ``difference`` (a gift card must hold it). None when neither can."""
    original = order.payment_history[0].payment_method_id if order.payment_history else None
    card = _gift_card(plan.user)
    card_id = card.id if card is not None else None
    options = [(original, "the original payment method of that order")] if original in plan.user.payment_methods else []
    if card_id not in (None, original):
        options.append((card_id, "your gift card"))
    if card_id is not None and card.balance - plan.gift_card_spent < max(difference, 0.0):
        options = [o for o in options if o[0] != card_id]
    if not options:
        return None
    choice = _pick(plan.rng, options)
    if choice[0] == card_id:
        plan.gift_card_spent += max(difference, 0.0)
        if card_id != original:  # the gift card's id is in the user's details only
            plan.need_user_details()
    return choice


def _items_text(order, items) -> str:
    names = Counter(i.name for i in order.items)
    parts = [i.name if names[i.name] == 1 else f"{i.name} ({', '.join(f'{k} {v}' for k, v in i.options.items())})"
             for i in items]
    return " and the ".join(parts)


def _cancel(plan: Plan) -> bool:
    order = plan.order("pending")
    if order is None:
        return False
    reason = _pick(plan.rng, ["no longer needed", "ordered by mistake"])
    said = "you no longer need it" if reason == "no longer needed" else "you ordered it by mistake"
    plan.requests.append(f"cancel your pending order {order.order_id} because {said}")
    plan.steps += [("get_order_details", {"order_id": order.order_id}),
                   ("cancel_pending_order", {"order_id": order.order_id, "reason": reason})]
    return True


def _return(plan: Plan) -> bool:
    order = plan.order("delivered")
    if order is None:
        return False
    k = 1 if len(order.items) == 1 or plan.rng.random() < 0.7 else 2
    picked = sorted(int(i) for i in plan.rng.choice(len(order.items), size=k, replace=False))
    items = [order.items[i] for i in picked]
    method = _refund_method(plan, order, 0.0)
    if method is None:
        return False
    plan.requests.append(f"return the {_items_text(order, items)} from your delivered order {order.order_id}, "
                         f"with the refund going to {method[1]}")
    plan.steps += [("get_order_details", {"order_id": order.order_id}),
                   ("return_delivered_order_items", {"order_id": order.order_id,
                                                     "item_ids": [i.item_id for i in items],
                                                     "payment_method_id": method[0]})]
    return True


def _alternatives(order) -> list:
    """(item, new variant) pairs of ``order``: available variants of an item's product with other options."""
    db = domain_data(DOMAIN).pristine_db
    return [(item, v) for item in order.items for v in db.products[item.product_id].variants.values()
            if v.available and v.item_id != item.item_id and v.options != item.options]


def _change_items(plan: Plan, status: str, write: str) -> bool:
    order = plan.order(status, accept=lambda o: bool(_alternatives(o)))
    if order is None:
        return False
    item, variant = _pick(plan.rng, _alternatives(order))
    difference = round(variant.price - item.price, 2)
    method = _refund_method(plan, order, difference)
    if method is None:
        return False
    changed = ", ".join(f"{k} {v}" for k, v in variant.options.items() if item.options.get(k) != v)
    name = _items_text(order, [item])
    verb = "exchange" if status == "delivered" else "change"
    plan.requests.append(f"{verb} the {name} in your {status} order {order.order_id} for the same item but with "
                         f"{changed}, paying or receiving any price difference with {method[1]}")
    plan.steps += [("get_order_details", {"order_id": order.order_id}),
                   ("get_product_details", {"product_id": item.product_id}),
                   (write, {"order_id": order.order_id, "item_ids": [item.item_id], "new_item_ids": [variant.item_id],
                            "payment_method_id": method[0]})]
    return True


def _order_address(plan: Plan) -> bool:
    order = plan.order("pending")
    address = _new_address(plan)
    if order is None or address is None or address == order.address:
        return False
    plan.requests.append(f"change the shipping address of your pending order {order.order_id} to "
                         f"{_address_text(address)}")
    plan.steps += [("get_order_details", {"order_id": order.order_id}),
                   ("modify_pending_order_address", {"order_id": order.order_id, **_address_args(address)})]
    return True


def _user_address(plan: Plan) -> bool:
    address = _new_address(plan)
    if address is None or any(name == "modify_user_address" for name, _ in plan.steps):
        return False
    plan.requests.append(f"update your default address to {_address_text(address)}")
    plan.steps.append(("modify_user_address", {"user_id": plan.user.user_id, **_address_args(address)}))
    return True


def _information(plan: Plan) -> bool:
    """Ask for one fact that appears verbatim in an order's details: what was paid, or a tracking number."""
    db = domain_data(DOMAIN).pristine_db
    choices = []
    for oid in plan.user.orders:
        order = db.orders[oid]
        if len(order.payment_history) == 1 and f"{order.payment_history[0].amount:.2f}" == str(
                order.payment_history[0].amount):
            choices.append((oid, f"how much you paid for your order {oid}", f"{order.payment_history[0].amount:.2f}"))
        if order.fulfillments and order.fulfillments[0].tracking_id:
            choices.append((oid, f"the tracking number of your order {oid}", order.fulfillments[0].tracking_id[0]))
    if not choices:
        return False
    oid, question, fact = _pick(plan.rng, choices)
    plan.requests.append(f"know {question}")
    plan.steps.append(("get_order_details", {"order_id": oid}))
    plan.communicate.append(fact)
    return True


BUILDERS: dict[str, Callable[[Plan], bool]] = {
    "cancel_pending_order": _cancel,
    "return_delivered_order_items": _return,
    "exchange_delivered_order_items": lambda p: _change_items(p, "delivered", "exchange_delivered_order_items"),
    "modify_pending_order_items": lambda p: _change_items(p, "pending", "modify_pending_order_items"),
    "modify_pending_order_address": _order_address,
    "modify_user_address": _user_address,
}


# ------------------------------------------------------------------------------------------ candidates


def task_id(split: str, seed: int, index: int) -> str:
    return f"{split}-{seed}-{index}"


def parse_task_id(value: str) -> tuple[str, int, int] | None:
    """``(split, seed, index)`` of a synthesized task id, None for any other id."""
    match = _ID.match(str(value))
    return (match[1], int(match[2]), int(match[3])) if match else None


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise ValueError(f"Unknown synthesized split {split!r}; available: {', '.join(SPLITS)}.")


def candidate(split: str, seed: int, index: int) -> Task | None:
    """Candidate ``index`` of ``split`` under ``seed`` (not yet verified); None when no customer fits its blueprint."""
    _check_split(split)
    rng = np.random.default_rng([SPLITS.index(split), seed, index])
    writes = _pick(rng, blueprints())
    db = domain_data(DOMAIN).pristine_db
    pool = customer_pool(split)
    for _ in range(CUSTOMER_TRIES):
        plan = Plan(user=db.users[_pick(rng, pool)], rng=rng, pool_split=split)
        builders = [BUILDERS[w] for w in writes] or [_information]
        if all(build(plan) for build in builders):
            return _task(task_id(split, seed, index), plan, writes)
    return None


def _task(tid: str, plan: Plan, writes: tuple[str, ...]) -> Task:
    user, rng = plan.user, plan.rng
    if rng.random() < 0.5:
        identify = ("find_user_id_by_email", {"email": user.email})
        known = f"You are {user.name.first_name} {user.name.last_name} and your email is {user.email}."
        unknown = None
    else:
        identify = ("find_user_id_by_name_zip", {"first_name": user.name.first_name,
                                                 "last_name": user.name.last_name, "zip": user.address.zip})
        known = f"You are {user.name.first_name} {user.name.last_name} and your zip code is {user.address.zip}."
        unknown = "You do not remember your email address."
    calls = [identify, *plan.reads, *plan.steps]
    reason = "You want to " + ". You also want to ".join(plan.requests) + "."
    return Task(
        id=tid,
        description=Description(purpose=f"Synthesized from the retail DB: {', '.join(writes) or INFO}.",
                                notes="envs.synth"),
        user_scenario=UserScenario(instructions=StructuredUserInstructions(
            domain=DOMAIN, reason_for_call=reason, known_info=known, unknown_info=unknown,
            task_instructions=_pick(rng, _PERSONAS))),
        evaluation_criteria=EvaluationCriteria(
            actions=[Action(action_id=f"{tid}_{i}", name=n, arguments=a) for i, (n, a) in enumerate(calls)],
            communicate_info=plan.communicate),
    )


# ------------------------------------------------------------------------------------------ verification


def _play(env: Tau2Env, task: Task, agent) -> tuple[float, dict]:
    env.reset(options={"task": task})
    for _ in range(len(agent)):
        _, reward, terminated, truncated, info = env.step(agent.act())
        if terminated or truncated:
            return reward, info
    raise RuntimeError(f"the oracle of {task.id} did not end its episode")


def wrong_variant(task: Task) -> Task:
    """The task with one gold write's arguments changed (or, without writes, a wrong fact to communicate): what an
    agent that got one argument wrong would do. Grading the true task on it must give 0."""
    tool_types = domain_data(DOMAIN).tool_types
    actions = [a.model_copy(deep=True) for a in task.evaluation_criteria.actions or []]
    criteria = task.evaluation_criteria.model_copy(update={"actions": actions})
    write = next((a for a in actions if tool_types.get(a.name) is ToolType.WRITE), None)
    if write is None:
        criteria.communicate_info = [_bump_last_digit(info) for info in criteria.communicate_info or []]
    else:
        write.arguments = _perturbed(write.name, write.arguments)
    return task.model_copy(update={"evaluation_criteria": criteria})


def _bump_last_digit(text: str) -> str:
    return text[:-1] + str((int(text[-1]) + 1) % 10)


def _perturbed(name: str, args: dict) -> dict:
    """A valid-looking call with one argument changed."""
    args = dict(args)
    if name == "cancel_pending_order":
        args["reason"] = "ordered by mistake" if args["reason"] == "no longer needed" else "no longer needed"
    elif "zip" in args:
        args["zip"] = _bump_last_digit(args["zip"])
    elif "new_item_ids" in args:
        db = domain_data(DOMAIN).pristine_db
        order = db.orders[args["order_id"]]
        item = next(i for i in order.items if i.item_id == args["item_ids"][0])
        others = [v.item_id for v in db.products[item.product_id].variants.values()
                  if v.available and v.item_id not in (item.item_id, args["new_item_ids"][0])]
        args["new_item_ids"] = [others[0]] if others else args["item_ids"]
    elif "item_ids" in args:
        order = domain_data(DOMAIN).pristine_db.orders[args["order_id"]]
        others = [i.item_id for i in order.items if i.item_id not in args["item_ids"]]
        args["item_ids"] = args["item_ids"][:-1] + [others[0]] if others else args["item_ids"] * 2
    return args


def verify(task: Task, env: Tau2Env | None = None) -> str | None:
    """None if the task is sound; else why not (one of ``REJECTIONS``)."""
    env = env or Tau2Env(domain=DOMAIN, max_turns=100)
    reward, info = _play(env, task, OracleAgent(task, DOMAIN))
    if reward < 1.0:
        return "oracle below 1.0"
    if info["tool_errors"] or info["invalid_actions"]:
        return "a gold call fails"
    reward, _ = _play(env, task, _StopAtOnce())
    if reward > 0.0:
        return "stopping at once scores"
    reward, _ = _play(env, task, OracleAgent(wrong_variant(task), DOMAIN))
    if reward > 0.0:
        return "a wrong argument scores"
    return None


class _StopAtOnce:
    def __len__(self) -> int:
        return 1

    def act(self, *_):
        return {"role": "assistant", "content": f"Goodbye. {STOP}"}


REJECTIONS = ("no customer fits", "duplicate", "oracle below 1.0", "a gold call fails", "stopping at once scores",
              "a wrong argument scores")


@dataclass
class Synthesis:
    tasks: list[Task]
    candidates: int
    rejected: Counter
    seconds: float

    @property
    def acceptance(self) -> float:
        return len(self.tasks) / max(self.candidates, 1)


def _signature(task: Task) -> str:
    return json.dumps([(a.name, a.arguments) for a in task.evaluation_criteria.actions], sort_keys=True)


def iter_verified(split: str, seed: int, rejected: Counter | None = None) -> Iterator[tuple[int, Task]]:
    """``(index, task)`` of every kept candidate of ``split`` under ``seed``, in index order (endless)."""
    env = Tau2Env(domain=DOMAIN, max_turns=100)
    seen, index = set(), 0
    rejected = Counter() if rejected is None else rejected
    while True:
        task = candidate(split, seed, index)
        reason = "no customer fits" if task is None else "duplicate" if _signature(task) in seen else verify(task, env)
        if reason is None:
            seen.add(_signature(task))
            yield index, task
        else:
            rejected[reason] += 1
        index += 1


@functools.lru_cache(maxsize=8)
def synthesize(split: str, n: int, seed: int = 0, max_candidates: int | None = None) -> Synthesis:
    """The first ``n`` verified tasks of ``split`` under ``seed``; ValueError if ``max_candidates`` (default 5n)
    run out first."""
    _check_split(split)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    limit, rejected, tasks, start = max_candidates or 5 * n, Counter(), [], time.perf_counter()
    for index, task in iter_verified(split, seed, rejected):
        if index >= limit:
            break
        tasks.append(task)
        if len(tasks) == n:
            return Synthesis(tasks, index + 1, rejected, time.perf_counter() - start)
    raise ValueError(f"only {len(tasks)} of {n} {split} tasks verified in {limit} candidates (rejected: "
                     f"{dict(rejected)})")


@functools.lru_cache(maxsize=4096)
def synthesized_task(value: str) -> Task:
    """The task a synthesized id names, verified; ValueError for a rejected candidate or a malformed id."""
    parsed = parse_task_id(value)
    if parsed is None:
        raise ValueError(f"{value!r} is not a synthesized task id (synth-train-SEED-INDEX or synth-test-SEED-INDEX)")
    task = candidate(*parsed)
    reason = "no customer fits" if task is None else verify(task)
    if reason is not None:
        raise ValueError(f"synthesized candidate {value!r} was rejected ({reason})")
    return task


def main(argv: list[str] | None = None) -> Synthesis:
    parser = argparse.ArgumentParser(description="Synthesize verified tau2 retail tasks and report on them.")
    parser.add_argument("--split", default="synth-train", choices=SPLITS)
    parser.add_argument("-n", type=int, default=1000, help="Verified tasks to synthesize.")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", default=None, help="Write the tasks here as a tau2 task file (JSON list).")
    a = parser.parse_args(argv)
    result = synthesize(a.split, a.n, a.seed)
    print(f"{a.split}, seed {a.seed}: {len(result.tasks)} verified of {result.candidates} candidates "
          f"({result.acceptance:.1%}) in {result.seconds:.0f} s; customers in the pool: {len(customer_pool(a.split))}")
    for reason in REJECTIONS:
        print(f"  rejected, {reason}: {result.rejected[reason]}")
    train, synth = intent_mix(blueprints()), intent_mix(gold_writes(t) for t in result.tasks)
    print("\n| intent | tau2 train | synthesized |\n|---|---|---|")
    for kind in sorted(set(train) | set(synth)):
        print(f"| {kind} | {train.get(kind, 0):.1%} | {synth.get(kind, 0):.1%} |")
    if a.output:
        with open(a.output, "w", encoding="utf-8") as f:
            json.dump([t.model_dump(mode="json") for t in result.tasks], f, indent=1)
    return result


if __name__ == "__main__":
    main()
