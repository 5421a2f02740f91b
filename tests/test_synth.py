"""Synthesized retail tasks: every kept task grades through tau2's evaluator, splits are disjoint by customer and
hold out tau2's test customers, the same seed gives the same tasks, and rows work wherever task rows go."""

import json

import pytest
from tau2.data_model.tasks import Task
from tau2.environment.toolkit import ToolType

import envs
from envs import synth
from envs.catalog import load_tasks, row_task, task_rows
from envs.oracle import OracleAgent
from envs.tasks import domain_data, get_task, split_ids

N = 60  # per split; ~15 s each


@pytest.fixture(scope="module")
def train():
    return synth.synthesize("synth-train", N, seed=0)


@pytest.fixture(scope="module")
def test():
    return synth.synthesize("synth-test", N // 2, seed=0)


@pytest.fixture(scope="module")
def env():
    return envs.Tau2Env(domain="retail", max_turns=100)


def play(env, task, actions):
    env.reset(options={"task": task.model_dump_json()})
    for action in actions:
        _, reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return reward, info
    raise AssertionError("episode did not end")


def oracle(task):
    agent = OracleAgent(task, "retail")
    return [agent.act() for _ in range(len(agent))]


def customers(task: Task) -> set[str]:
    """Who a task is about, read from its gold arguments with the DB (independently of envs.synth)."""
    db = domain_data("retail").pristine_db
    found = set()
    for a in task.evaluation_criteria.actions or []:
        args = a.arguments
        found |= {args["user_id"]} if "user_id" in args else set()
        found |= {db.orders[args["order_id"]].user_id} if args.get("order_id") in db.orders else set()
        if a.name == "find_user_id_by_email":
            found |= {u for u, user in db.users.items() if user.email == args["email"]}
        if a.name == "find_user_id_by_name_zip":
            found |= {u for u, user in db.users.items() if (user.name.first_name, user.name.last_name,
                                                            user.address.zip) == (args["first_name"],
                                                                                  args["last_name"], args["zip"])}
    return found


def test_every_kept_task_grades_one_for_the_oracle_and_zero_for_an_agent_that_stops(train, test, env):
    for task in train.tasks + test.tasks:
        reward, info = play(env, task, oracle(task))
        assert reward == 1.0 and info["tool_errors"] == 0, task.id
        assert info["reward_info"]["db_check"] is not None or task.evaluation_criteria.communicate_info
        reward, _ = play(env, task, [{"role": "assistant", "content": "Bye. ###STOP###"}])
        assert reward == 0.0, task.id


def test_a_wrong_argument_in_a_gold_write_scores_zero(train, env):
    tool_types = domain_data("retail").tool_types
    for task in train.tasks[:20]:
        wrong = synth.wrong_variant(task)
        changed = [(a.name, a.arguments, b.arguments) for a, b in zip(task.evaluation_criteria.actions,
                                                                      wrong.evaluation_criteria.actions, strict=True)
                   if a.arguments != b.arguments]
        writes = [a for a in task.evaluation_criteria.actions if tool_types.get(a.name) is ToolType.WRITE]
        assert len(changed) == (1 if writes else 0)
        if not writes:
            assert wrong.evaluation_criteria.communicate_info != task.evaluation_criteria.communicate_info
        reward, _ = play(env, task, oracle(wrong))
        assert reward == 0.0, task.id


def test_gold_actions_identify_the_user_first_and_read_before_they_write(train):
    for task in train.tasks:
        actions = task.evaluation_criteria.actions
        assert actions[0].name in ("find_user_id_by_email", "find_user_id_by_name_zip")
        info = task.user_scenario.instructions
        assert info.domain == "retail" and info.reason_for_call and info.known_info
        orders = {a.arguments["order_id"] for a in actions if "order_id" in a.arguments}
        assert all(o in info.reason_for_call for o in orders)  # the user names every order the agent acts on


def test_splits_are_disjoint_by_customer_and_hold_out_tau2_test_customers(train, test):
    tau2_test = set().union(*(customers(get_task("retail", t)) for t in split_ids("retail", "test")))
    tau2_all = set().union(*(customers(get_task("retail", t)) for t in split_ids("retail", "base")))
    train_users = set().union(*(customers(t) for t in train.tasks))
    test_users = set().union(*(customers(t) for t in test.tasks))
    assert all(len(customers(t)) == 1 for t in train.tasks + test.tasks)
    assert len(tau2_test) >= 25 and not train_users & test_users
    assert not train_users & tau2_test and not test_users & tau2_all
    assert not set(synth.customer_pool("synth-train")) & set(synth.customer_pool("synth-test"))
    # Disjoint customers own disjoint orders: no order id appears in both splits.
    def orders(tasks):
        return {a.arguments["order_id"] for t in tasks for a in t.evaluation_criteria.actions if "order_id" in a.arguments}
    assert not orders(train.tasks) & orders(test.tasks)


def test_same_seed_same_tasks_other_seed_other_tasks(train):
    again = synth.synthesize.__wrapped__("synth-train", 10, seed=0)
    assert [t.model_dump_json() for t in again.tasks] == [t.model_dump_json() for t in train.tasks[:10]]
    other = synth.synthesize("synth-train", 10, seed=1)
    assert {t.model_dump_json() for t in other.tasks}.isdisjoint(t.model_dump_json() for t in train.tasks[:10])


def test_intent_mix_follows_tau2_train(train):
    want, got = synth.intent_mix(synth.blueprints()), synth.intent_mix(synth.gold_writes(t) for t in train.tasks)
    assert set(got) <= set(want)
    assert all(abs(got.get(k, 0.0) - v) <= 0.15 for k, v in want.items()), (want, got)  # 60 tasks: a loose bound
    assert train.acceptance > 0.5 and sum(train.rejected.values()) == train.candidates - len(train.tasks)


def test_an_id_names_its_task_in_any_process_and_rejected_ids_are_refused(train):
    task = train.tasks[7]
    assert synth.synthesized_task.__wrapped__(task.id).model_dump_json() == task.model_dump_json()
    kept = {synth.parse_task_id(t.id)[2] for t in train.tasks}
    rejected = next(i for i in range(train.candidates) if i not in kept)
    with pytest.raises(ValueError, match="rejected"):
        synth.synthesized_task(synth.task_id("synth-train", 0, rejected))
    with pytest.raises(ValueError, match="unknown retail task ids: synth-train-0-x"):
        task_rows("retail", ["synth-train-0-x"])


def test_verify_rejects_tasks_that_cannot_discriminate(train):
    task = train.tasks[0]
    empty = task.model_copy(update={"evaluation_criteria": task.evaluation_criteria.model_copy(
        update={"actions": task.evaluation_criteria.actions[:1], "communicate_info": []})})
    assert synth.verify(empty) == "stopping at once scores"
    db = domain_data("retail").pristine_db
    delivered = next(o for o in db.orders.values() if o.status == "delivered")
    failing = task.model_copy(update={"evaluation_criteria": task.evaluation_criteria.model_copy(update={"actions": [
        *task.evaluation_criteria.actions[:1], task.evaluation_criteria.actions[0].model_copy(update={
            "name": "cancel_pending_order", "arguments": {"order_id": delivered.order_id, "reason": "no longer needed"}})],
        "communicate_info": []})})
    assert synth.verify(failing) == "a gold call fails"


def test_rows_reset_the_env_and_recipes_read_them(env):
    rows = load_tasks("retail", "synth-test", n=3, seed=0)
    assert rows.column_names == ["task_id", "domain", "split", "task"] and len(rows) == 3
    obs, info = env.reset(options=rows[1])
    task = row_task("retail", rows[1])
    assert info["task_id"] == rows[1]["task_id"] == task.id
    orders = [a.arguments["order_id"] for a in task.evaluation_criteria.actions if "order_id" in a.arguments]
    assert orders and all(o in obs[1]["content"] for o in orders)  # the scripted user opens with the request
    mixed = task_rows("retail", ["5", rows[0]["task_id"]])
    assert mixed[0]["task"] is None and json.loads(mixed[1]["task"])["id"] == rows[0]["task_id"]
    assert load_tasks("retail", "train", n=4)["task_id"] == list(split_ids("retail", "train")[:4])
    with pytest.raises(ValueError, match="needs n"):
        load_tasks("retail", "synth-train")
    with pytest.raises(ValueError, match="retail"):
        load_tasks("airline", "synth-train", n=2)
