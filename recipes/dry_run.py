"""`grpo_retail.py --dry_run true`: what a training run of a config needs, checked on any machine (no GPU needed).

The config is parsed as training parses it (`grpo_retail.parse_args`); then a plan is printed and checked:

- the policy model and how TRL generates with it (for a vLLM server: the `trl vllm-serve` command it expects at
  `vllm_server_host:vllm_server_port`), attention, dtype / bf16, LoRA;
- the user simulator, and for an `openai` user the URL litellm will POST to and the model name the server will be
  asked for (resolved by litellm as at run time: `envs.users.resolve_endpoint`), with start commands for a vLLM
  and a `transformers serve` user server;
- the task splits, the accelerate world size (`--accelerate_config`, else `WORLD_SIZE`, else 1), the devices visible.

Problems: an extra the config needs that is not importable (vllm, deepspeed, peft), fewer GPUs visible than training
processes, a user-model name litellm would send differently from the configured one, an env that does not build, an
unknown attention or dtype, tasks that do not load, an output_dir the run would refuse. None: exit 0; else one
`error:` line and exit 2, after the plan. bf16 asked on a machine without a bf16 device is a note here.

Left out: no weights are loaded and nothing is downloaded (a hub id is only printed; a local folder's config.json is
read); no endpoint is contacted (a server that is down or serves another name shows at the first env reset of a real
run); synthesized splits are not synthesized past their first task (their size is the configured count); an `hf`
user's model is not loaded (nor its env built); GPU memory is not estimated; the chat template's tool-call support is
not checked (that needs the tokenizer, which a hub id would download).
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import recipe_utils as ru

LOCAL_HOSTS = ("localhost", "127.0.0.1", "0.0.0.0", "::1")


@dataclass
class Plan:
    """What the dry run found: printed lines, notes, problems, and the key facts (for callers and tests)."""

    lines: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    facts: dict = field(default_factory=dict)

    def add(self, text: str) -> None:
        self.lines.append(text)


def parse(parse_args, argv: list[str] | None):
    """`parse_args(argv)` plus a note. A config asking for bf16 fails TrainingArguments' check on a machine without a
    bf16 device unless use_cpu; if the parse fails so here, and the same argv with `--use_cpu true` parses and asks for
    a dry run with bf16, that parse is used and noted (use_cpu as configured stays false). Anything else re-raises."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return (*parse_args(argv), None)
    except ru.RecipeError as refused:
        if bf16_device():
            raise
        try:
            script, args, model_args = parse_args([*argv, "--use_cpu", "true"])
        except ru.RecipeError:
            raise refused from None
        if not (script.dry_run and args.bf16):
            raise refused
        args.use_cpu = False  # as configured: only this dry run's parse had it
        note = ("bf16: true, but this machine has no bf16 device: TrainingArguments refuses that without use_cpu, "
                "so the dry run parsed the config with --use_cpu true (a real run here stops at that check)")
        return script, args, model_args, note


def bf16_device() -> bool:
    from transformers.utils import is_torch_bf16_gpu_available

    return is_torch_bf16_gpu_available()


def report(script, args, model_args, parse_note: str | None = None) -> dict:
    """Print the plan and its problems; RecipeError (one line) if there is any problem, else the plan as a dict."""
    plan = Plan()
    if parse_note:
        plan.notes.append(parse_note)
    elif args.bf16 and not bf16_device():
        plan.notes.append("bf16: true, but this machine has no bf16 device (fine for a dry run)")
    plan.add("dry run: no weights loaded, nothing downloaded, no endpoint contacted")
    policy(plan, script, args, model_args)
    user(plan, script.domain, args)
    tasks(plan, script)
    launch(plan, script, args, model_args)
    print("\n".join(plan.lines))
    for title, items in (("notes", plan.notes), ("problems", plan.problems)):
        print(f"{title}:" + ("".join(f"\n  - {item}" for item in items) if items else " none"))
    if plan.problems:
        count = len(plan.problems)
        raise ru.RecipeError(f"dry run found {count} problem{'s' * (count > 1)}: " + "; ".join(plan.problems))
    return {"lines": plan.lines, "notes": plan.notes, "problems": plan.problems, **plan.facts}


# --------------------------------------------------------------------------------------------------- policy


def policy(plan: Plan, script, args, model_args) -> None:
    name = model_args.model_name_or_path
    plan.facts["model"] = name
    plan.add("policy")
    plan.add(f"  model: {model_source(plan, script, name)}")
    plan.add(f"  generation: {generation(plan, args, name)}")
    try:
        attn = ru.check_attn_implementation(model_args.attn_implementation)
    except ru.RecipeError as e:
        attn = model_args.attn_implementation
        plan.problems.append(str(e))
    try:
        dtype = ru.check_dtype(model_args.dtype)
    except ru.RecipeError as e:
        dtype = model_args.dtype
        plan.problems.append(str(e))
    plan.add(f"  attention: {attn}; dtype: {dtype}; bf16: {str(args.bf16).lower()}; use_cpu: "
             f"{str(args.use_cpu).lower()}")
    if model_args.use_peft:
        targets = ", ".join(model_args.lora_target_modules or ["PEFT's defaults"])
        params = model_args.lora_target_parameters
        plan.add(f"  peft: LoRA r={model_args.lora_r} alpha={model_args.lora_alpha} on modules {targets}"
                 + (f"; on parameters {', '.join(params)}" if params else ""))
        missing(plan, "peft", "use_peft is true")
    else:
        plan.add("  peft: off (full fine-tuning)")


def model_source(plan: Plan, script, name: str | None) -> str:
    """Where the run gets the policy's weights; a local folder's config.json is read, nothing is fetched."""
    if name is None:
        return (f"null: the warm start of {script.warm_start_config} (built into the cache folder {ru.cache_dir()} "
                "on first use)")
    if name in (ru.TINY, ru.SMOLLM2) and not Path(name).exists():
        what = "the random-init tiny SinkMoe" if name == ru.TINY else "SmolLM2-135M-Instruct, converted"
        return f"{name}: {what} (cache folder {ru.cache_dir()}, built offline on first use)"
    path = Path(name)
    if path.is_dir():
        config = path / "config.json"
        if not config.exists():
            plan.problems.append(f"model folder {name!r} has no config.json")
            return f"{name} (local folder, no config.json)"
        config = json.loads(config.read_text(encoding="utf-8"))
        return f"{name} (local folder: {config.get('model_type')}, {', '.join(config.get('architectures') or [])})"
    from huggingface_hub import try_to_load_from_cache

    try:
        cached = isinstance(try_to_load_from_cache(name, "config.json"), str)
    except ValueError:  # HFValidationError: not "name" or "namespace/name"
        plan.problems.append(f"model {name!r} is neither a local folder nor a hub id")
        return f"{name} (neither a local folder nor a hub id)"
    return f"{name} (hub id, {'in' if cached else 'not in'} the local HF cache; the run fetches it, the dry run does not)"


def generation(plan: Plan, args, name: str | None) -> str:
    """How TRL generates rollouts: HF generate, colocated vLLM, or a vLLM server (and its start command)."""
    if not args.use_vllm:
        return "transformers generate in each training process" + (
            " (rollout KV cache across turns)" if args.rollout_kv_cache else "")
    missing(plan, "vllm", "use_vllm is true")
    if args.vllm_mode != "server":
        return (f"vLLM {args.vllm_mode} in each training process (gpu_memory_utilization "
                f"{args.vllm_gpu_memory_utilization}, tensor_parallel_size {args.vllm_tensor_parallel_size}); "
                "no server to start")
    if args.vllm_server_base_url:
        base = args.vllm_server_base_url.rstrip("/")
        host, port = urlparse(base).hostname, urlparse(base).port or args.vllm_server_port
    else:
        host, port = args.vllm_server_host, args.vllm_server_port
        base = f"http://{host}:{port}"
    command = f"trl vllm-serve --model {name} --port {port}"
    plan.facts.update(vllm_command=command, vllm_base_url=base)
    plan.facts["vllm_local"] = host in LOCAL_HOSTS
    where = "" if host in LOCAL_HOSTS else f" on {host}"
    return (f"vLLM server mode: TRL's client connects to {base} (weight sync on group port {args.vllm_group_port}); "
            f"start it first{where}, on GPUs of its own:\n    {command}")


def missing(plan: Plan, module: str, why: str) -> None:
    if importlib.util.find_spec(module) is None:
        plan.problems.append(f"{module} is not importable but {why}: pip install {module} (or the project's gpu extra)")


# --------------------------------------------------------------------------------------------------- user


def user(plan: Plan, domain: str, args) -> None:
    kwargs = dict(args.env_kwargs or {})
    kind = kwargs.get("user", "scripted")
    plan.facts["user_kind"] = kind
    plan.add("user simulator")
    if kind == "openai":
        openai_user(plan, kwargs)
    elif kind == "hf":
        plan.add(f"  kind: hf, a local transformers model in each env: {kwargs.get('model')} (not loaded here)")
    else:
        plan.add(f"  kind: {kind}")
    try:
        env_id = ru.env_id_for(domain, args.env_id)
    except ru.RecipeError as e:
        plan.problems.append(str(e))
        return
    plan.add(f"  env: {env_id}" + (" (not built: its hf user would load weights)" if kind == "hf" else " (builds)"))
    if kind != "hf":
        build_env(plan, env_id, kwargs, args.rollout_budget)


def build_env(plan: Plan, env_id: str, kwargs: dict, budget) -> None:
    """`gymnasium.make` as the run does it (no reset: no user call is made), so bad env/user settings show here."""

    import envs  # noqa: F401  (registers the Gymnasium ids)

    try:
        budget.env_factory(env_id, ru.resolve_env_kwargs(kwargs))().close()
    except Exception as e:  # any failure to build is a setup problem
        plan.lines[-1] = plan.lines[-1].replace(" (builds)", " (does not build)")
        plan.problems.append(f"env {env_id} does not build with env_kwargs {kwargs}: {type(e).__name__}: {e}")


def openai_user(plan: Plan, kwargs: dict) -> None:
    """The endpoint an `openai` user calls, as litellm resolves it at run time, and how to start a server for it."""
    from envs.users import OPENAI_COMPATIBLE, litellm_route, resolve_endpoint

    model, provider, api_base = kwargs.get("model"), kwargs.get("provider", "openai"), kwargs.get("api_base")
    plan.add(f"  kind: openai (tau2's LLM user); model {model!r}, provider {provider!r}, litellm route "
             f"{litellm_route(str(model), provider)!r}")
    try:
        endpoint = resolve_endpoint(str(model), provider, api_base)
    except ValueError as e:
        plan.problems.append(str(e))
        return
    url = endpoint.url or f"litellm's default endpoint for provider {endpoint.provider!r}"
    plan.facts.update(user_url=endpoint.url, user_served_model=endpoint.served_model, user_model=model)
    plan.add(f"  POST {url} with model {endpoint.served_model!r}")
    if api_base is not None and endpoint.served_model != model:
        plan.problems.append(f"litellm would ask {api_base} for {endpoint.served_model!r}, not {model!r} "
                             f"(provider: null makes model a litellm route; leave provider out to send it verbatim)")
    if api_base is None or endpoint.provider not in OPENAI_COMPATIBLE:
        key = "OPENAI_API_KEY" if endpoint.provider == "openai" else "the provider's key"
        plan.add(f"  a hosted API: key from {key}" + (f" (set: {'yes' if os.environ.get(key) else 'no'})"
                                                    if key == "OPENAI_API_KEY" else ""))
        return
    parsed = urlparse(api_base)
    port = parsed.port or (443 if parsed.scheme == "https" else 80)
    where = "" if parsed.hostname in LOCAL_HOSTS else f" (on {parsed.hostname})"
    commands = {"vllm": f"vllm serve {endpoint.served_model} --port {port}",
                "transformers": f"transformers serve {endpoint.served_model} --port {port}"}
    plan.facts.update(user_commands=commands, user_local=parsed.hostname in LOCAL_HOSTS)
    plan.add(f"  start a user server{where} on GPUs of its own (the name it serves must be {endpoint.served_model!r}; "
             f"a local checkpoint: vllm serve PATH --served-model-name {endpoint.served_model}):\n"
             f"    {commands['vllm']}\n    or: {commands['transformers']}")


# --------------------------------------------------------------------------------------------------- tasks, launch


def tasks(plan: Plan, script) -> None:
    from envs import synth

    plan.add("tasks")
    for role, split, ids, n in (("train", script.train_split, script.task_ids, script.num_train_tasks),
                                ("eval", script.eval_split, script.eval_task_ids, script.num_eval_tasks)):
        try:
            if ids or split not in synth.SPLITS or n is None:
                count = len(ru.task_set(script.domain, split, ids, n, script.task_seed))
                what = f"{count} tasks ({script.domain} {'named ids' if ids else split})"
            else:  # synthesizing hundreds takes minutes: the first one checks the split, the count is the config's
                ru.task_set(script.domain, split, None, 1, script.task_seed)
                count, what = n, f"{n} tasks ({script.domain} {split}, seed {script.task_seed}, synthesized at start)"
        except ru.RecipeError as e:
            plan.problems.append(f"{role} tasks: {e}")
            continue
        plan.facts[f"{role}_tasks"] = count
        plan.add(f"  {role}: {what}" + (" (no evaluation)" if role == "eval" and not count else ""))


def launch(plan: Plan, script, args, model_args) -> None:
    """World size and backend (accelerate config), the devices visible, and whether they are enough."""
    import torch

    world, cpu, backend = accelerate_settings(plan, script.accelerate_config)
    visible = torch.cuda.device_count()
    plan.facts.update(world_size=world, visible_gpus=visible)
    plan.add("launch")
    plan.add(f"  accelerate: {backend}")
    plan.add(f"  world size: {world}; visible: {f'{visible} CUDA GPUs' if visible else 'CPU only (no CUDA GPU)'}")
    servers = [s for s, on in (("the policy vLLM server's", plan.facts.get("vllm_local")),
                               ("the user server's", plan.facts.get("user_local"))) if on]
    if not (cpu or args.use_cpu):
        extra = f" + {' + '.join(servers)}" if servers else ""
        plan.add(f"  GPUs: {world} for the training processes{extra}")
        if visible < world:
            plan.problems.append(f"{world} GPUs needed for the {world} training processes, {visible} visible"
                                 + (f" (and {' and '.join(servers)} GPUs come on top)" if servers else ""))
    elif args.use_vllm:
        plan.problems.append("use_vllm needs CUDA GPUs, but the run is on CPU")
    if not script.overwrite_output_dir:
        try:
            ru.check_output_dir(args.output_dir, args.resume_from_checkpoint, False)
        except ru.RecipeError as e:
            plan.problems.append(str(e))


def accelerate_settings(plan: Plan, path: str | None) -> tuple[int, bool, str]:
    """(world size, CPU-only, description) from an accelerate config file, else from WORLD_SIZE (default 1)."""
    if path is None:
        world = int(os.environ.get("WORLD_SIZE", 1))
        return world, False, f"no --accelerate_config: world size {world} from WORLD_SIZE (unset: 1)"
    from accelerate.commands.config.config_args import load_config_from_file

    try:
        config = load_config_from_file(path)
    except Exception as e:  # a missing or malformed file
        plan.problems.append(f"cannot read accelerate config {path!r}: {type(e).__name__}: {e}")
        return 1, False, f"{path} (unreadable)"
    kind = getattr(config.distributed_type, "value", config.distributed_type)
    detail = {"FSDP": f"FSDP version {(config.fsdp_config or {}).get('fsdp_version', 1)}",
              "DEEPSPEED": f"DeepSpeed ZeRO stage {(config.deepspeed_config or {}).get('zero_stage')}",
              "MULTI_GPU": "DDP", "NO": "no distributed backend"}.get(kind, kind)
    if kind == "DEEPSPEED":
        missing(plan, "deepspeed", f"{path} is a DeepSpeed config")
    plan.facts["distributed_type"] = kind
    return (config.num_processes, bool(config.use_cpu),
            f"{path}: {detail}, {config.num_processes} process{'es' * (config.num_processes != 1)}, "
            f"mixed_precision {config.mixed_precision}"
            + (", CPU" if config.use_cpu else ""))

