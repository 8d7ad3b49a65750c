"""How a run directory stores evaluable policies, and how eval.py loads them back.

Layout (one folder per method):

    RUN_DIR/policies/<method>/params.msgpack   flax.serialization msgpack of the params pytree
    RUN_DIR/policies/<method>/spec.json        {"format", "version", "method", "kind", "env",
                                                "obs_dim", "act_dim", "configs", "params_sha256",
                                                + kind fields, e.g. "fill"; + anything else}

Both files are written atomically (temp file in the same folder, then os.replace); the params
go first and the spec records their sha256, so a spec always points at complete params and a
truncated or swapped params file is reported, not silently loaded.

Kinds (order_jax.policy_spec's registry; `register_kind` adds more): "raw" and "order" are
registered by order_jax.policies (imported here), the baselines' "iql_r", "continuous" and
"raw_proxy" by importing order_jax.baselines, which train.py, eval.py and
order_jax.experiments do:
  "raw"    an IQL actor on raw states; spec["fill"] in {"none", "zero", "last"}
           ("none" = oracle, evaluated on the full state); configs {"iql": IQLConfig fields}.
  "order"  ORDER's proxy policy; params {"vq", "proxy", "actor"};
           configs {"vq": VQConfig, "proxy": ProxyConfig, "iql": IQLConfig fields}.

Method names used by the pipeline: "oracle", "order", "iql_fz", "iql_fa" (later "iql_r", ...).

  save_policy(run_dir, method, kind, params, spec) -> folder path
  Export(method, kind, params, spec)   one method of a training run, params vmapped over seeds
  export_per_seed(run_dir, seeds, exports) -> methods written   every training seed's policies,
                                       for the pipeline's methods and the extra methods alike
  seed_run_dirs(run_dir, seeds) ; policy_targets(run_dir, seeds) ; take_seed(tree, j)
  load_policies(run_dir, methods=None, env=None) -> {method: (Policy, params, spec)}
  full_state(spec) -> bool   whether the evaluator must hand this policy the full state
  with_proxy_gate(loaded, gate) -> loaded   the noise-aware ORDER policies rebuilt with
                                       ProxyConfig.corruption_gate = gate (execution only)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

# policies registers the "raw" and "order" kinds; policy_io knows kinds only from the registry.
from order_jax import atomic, policies, policy_spec

FORMAT, VERSION = "order-jax-policy", 1
PARAMS_FILE, SPEC_FILE = "params.msgpack", "spec.json"
_METHOD_RE = re.compile(r"^[a-z0-9][a-z0-9_\-]*$")


# Re-exported: callers read policies through this module.
PolicyFileError, config_dict, register_kind = (policy_spec.PolicyFileError, policy_spec.config_dict,
                                               policy_spec.register_kind)


def _registered() -> str:
    return (f"registered kinds: {policy_spec.kinds()} (the baselines' kinds are registered by "
            "importing order_jax.baselines)")


def full_state(spec: dict) -> bool:
    """True for policies that need the whole state (the oracle): raw with fill "none", or an
    explicit spec["full_state"]."""
    return bool(spec.get("full_state", spec.get("kind") == "raw" and spec.get("fill") == "none"))


def _folder(run_dir, method: str) -> Path:
    return Path(run_dir) / "policies" / method


def save_policy(run_dir, method: str, kind: str, params, spec: dict) -> Path:
    """Writes params + spec for `method` under RUN_DIR/policies/<method>/ (atomically).

    spec must hold "env", "obs_dim", "act_dim", "configs" (+ "fill" for kind "raw"); the
    format, version, method, kind and params checksum are added here. The policy is rebuilt
    and traced once before writing, so a spec that cannot be loaded is never saved.
    """
    if not isinstance(method, str) or not _METHOD_RE.match(method):
        raise ValueError(f"method name {method!r}: expected lowercase letters, digits, '_' or '-'")
    if policy_spec.builder_for(kind) is None:
        raise ValueError(f"unknown policy kind {kind!r}; {_registered()}")
    full = dict(spec)
    for k in ("env", "obs_dim", "act_dim", "configs"):
        if k not in full:
            raise ValueError(f"save_policy({method!r}): spec lacks field {k!r}")
    full.update(format=FORMAT, version=VERSION, method=method, kind=kind)
    params = jax.tree.map(jnp.asarray, params)
    blob = serialization.msgpack_serialize(jax.tree.map(lambda a: jax.device_get(a), params))
    full["params_sha256"] = hashlib.sha256(blob).hexdigest()
    where = f"save_policy({method!r})"
    _check_env_fields(full, where)
    policy = _build(full, where)
    _check_traces(policy, params, full, where)
    text = json.dumps(full, indent=2, sort_keys=True, default=_json_default)
    folder = _folder(run_dir, method)
    folder.mkdir(parents=True, exist_ok=True)
    atomic.write_bytes(folder / PARAMS_FILE, blob)
    atomic.write_bytes(folder / SPEC_FILE, text.encode())
    return folder


class Export(NamedTuple):
    """One method of a training run: `params` vmapped over its training seeds (leading axis S;
    a leaf shared by every seed is broadcast to it), `spec` as for save_policy without the
    seed's "train_seed"."""
    method: str
    kind: str
    params: Any
    spec: dict


def seed_run_dirs(run_dir, seeds) -> dict[int, Path]:
    """Where each training seed's policies live: RUN_DIR itself for a one-seed run; for
    several seeds RUN_DIR/seed-<s> each (RUN_DIR/policies then holds the first seed's)."""
    if len(seeds) == 1:
        return {int(seeds[0]): Path(run_dir)}
    return {int(s): Path(run_dir) / f"seed-{int(s)}" for s in seeds}


def policy_targets(run_dir, seeds) -> list[tuple[int, Path]]:
    """(seed index, folder) for every folder a run saves policies into: each training seed's
    (seed_run_dirs), and for several seeds RUN_DIR itself, holding the first seed's."""
    targets = [(i, out) for i, out in enumerate(seed_run_dirs(run_dir, seeds).values())]
    return targets + ([(0, Path(run_dir))] if len(seeds) > 1 else [])


def take_seed(tree, j: int):
    """Seed j's slice of a vmapped pytree, taken on the host: indexing device arrays leaf by
    leaf would compile one tiny program per leaf shape (tens of seconds on this CPU)."""
    return jax.tree.map(lambda x: np.asarray(x)[j], tree)


def export_per_seed(run_dir, seeds, exports, processes=None) -> list[str]:
    """Saves every Export for each training seed into policy_targets(run_dir, seeds), the
    seed's slice of its params with spec["train_seed"]; returns the methods written.
    `processes` (an order_jax.distributed.Processes): under jax.distributed the params hold
    this process's block of the seeds, and only their folders are written (the folders a
    one-process run writes)."""
    exports = [e._replace(params=jax.device_get(e.params)) for e in exports]
    first, owned = ((0, len(seeds)) if processes is None
                    else (processes.offset(seeds), len(processes.share(seeds))))
    for j, out in policy_targets(run_dir, seeds):
        if not first <= j < first + owned:
            continue
        for e in exports:
            save_policy(out, e.method, e.kind, take_seed(e.params, j - first),
                        {**e.spec, "train_seed": int(seeds[j])})
    return [e.method for e in exports]


def _json_default(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    if dataclasses.is_dataclass(o):
        return config_dict(o)
    raise TypeError(f"spec value of type {type(o).__name__} is not JSON-serialisable")


def _build(spec: dict, where: str) -> policies.Policy:
    kind = spec.get("kind")
    builder = policy_spec.builder_for(kind) if isinstance(kind, str) else None
    if builder is None:
        raise PolicyFileError(f"{where}: field 'kind' is {kind!r}; {_registered()}")
    for k in ("obs_dim", "act_dim"):
        if not isinstance(spec.get(k), int) or spec[k] < 1:
            raise PolicyFileError(f"{where}: field {k!r} must be a positive int, got {spec.get(k)!r}")
    return builder(spec, where)


def _check_traces(policy, params, spec: dict, where: str) -> None:
    """Traces act once on abstract inputs: params of the wrong shape fail here, not mid-sweep."""
    M, A = spec["obs_dim"], spec["act_dim"]
    try:
        def one(p):
            carry = policy.init_carry(p, 2)
            keys = jax.random.split(jax.random.PRNGKey(0), 2)
            extra = {"prev_reward": jnp.zeros((2,))} if policy.uses_reward else {}
            return policy.act(p, carry, jnp.zeros((2, M)), jnp.ones((2, M)), jnp.zeros((2, A)), keys,
                              **extra)[0]
        out = jax.eval_shape(one, params)
    except Exception as e:  # noqa: BLE001 — any failure here means params and spec disagree
        raise PolicyFileError(f"{where}: params do not fit the spec (obs_dim {M}, act_dim {A}, "
                              f"kind {spec.get('kind')!r}): {type(e).__name__}: {e}") from None
    if tuple(out.shape) != (2, A):
        raise PolicyFileError(f"{where}: policy returns actions of shape {tuple(out.shape)[1:]}, "
                              f"spec says act_dim {A}")


def list_methods(run_dir) -> list[str]:
    root = Path(run_dir) / "policies"
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / SPEC_FILE).exists())


def load_policy(run_dir, method: str, env: str | None = None):
    """(Policy, params, spec) of one method; PolicyFileError names the file and field."""
    folder = _folder(run_dir, method)
    spec_path, params_path = folder / SPEC_FILE, folder / PARAMS_FILE
    if not spec_path.exists():
        have = list_methods(run_dir)
        raise PolicyFileError(f"{spec_path}: no policy for method {method!r} in {run_dir} "
                              f"(found: {', '.join(have) if have else 'none'})")
    try:
        spec = json.loads(spec_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PolicyFileError(f"{spec_path}: not valid JSON ({e})") from None
    where = str(spec_path)
    if not isinstance(spec, dict) or spec.get("format") != FORMAT:
        raise PolicyFileError(f"{where}: field 'format' must be {FORMAT!r}")
    if spec.get("version") != VERSION:
        raise PolicyFileError(f"{where}: field 'version' is {spec.get('version')!r}, this code reads {VERSION}")
    if env is not None and spec.get("env") != env:
        raise PolicyFileError(f"{where}: field 'env' is {spec.get('env')!r}, but env {env!r} was requested")
    _check_env_fields(spec, where)
    policy = _build(spec, where)
    if not params_path.exists():
        raise PolicyFileError(f"{params_path}: params file missing (spec present)")
    blob = params_path.read_bytes()
    if hashlib.sha256(blob).hexdigest() != spec.get("params_sha256"):
        raise PolicyFileError(f"{params_path}: checksum does not match field 'params_sha256' of "
                              f"{SPEC_FILE} (corrupt or replaced file)")
    try:
        params = serialization.msgpack_restore(blob)
    except Exception as e:  # noqa: BLE001 — msgpack raises several types
        raise PolicyFileError(f"{params_path}: cannot decode msgpack ({type(e).__name__}: {e})") from None
    params = jax.tree.map(jnp.asarray, params)
    _check_traces(policy, params, spec, f"{params_path}")
    return policy, params, spec


def _check_env_fields(spec: dict, where: str) -> None:
    from order_jax import envs

    try:
        es = envs.get_spec(spec.get("env"))
    except ValueError as e:
        raise PolicyFileError(f"{where}: field 'env': {e}") from None
    for k, want in (("obs_dim", es.obs_dim), ("act_dim", es.act_dim)):
        if spec.get(k) != want:
            raise PolicyFileError(f"{where}: field {k!r} is {spec.get(k)!r}, env {es.name!r} has {want}")
    phys = spec.get("physics")
    if phys is not None and phys != es.physics.as_dict():
        raise PolicyFileError(f"{where}: field 'physics' is {phys}, but env {es.name!r} is evaluated "
                              f"with {es.physics.as_dict()} (a policy trained on other physics is "
                              "another task)")


def load_policies(run_dir, methods=None, env: str | None = None) -> dict:
    """{method: (Policy, params, spec)} for `methods` (default: every saved method).

    All loaded specs must name the same env (and `env`, when given)."""
    if not Path(run_dir).is_dir():
        raise PolicyFileError(f"{run_dir}: run directory does not exist")
    names = list(methods) if methods else list_methods(run_dir)
    if not names:
        raise PolicyFileError(f"{Path(run_dir) / 'policies'}: no saved policies")
    out = {m: load_policy(run_dir, m, env) for m in names}
    envs_seen = {spec["env"] for _, _, spec in out.values()}
    if len(envs_seen) > 1:
        raise PolicyFileError(f"{run_dir}: policies for different envs {sorted(envs_seen)}; pass --env")
    return out


def with_proxy_gate(loaded: dict, gate: float) -> dict:
    """`loaded` ({method: (Policy, params, spec)}) with every noise-aware ORDER policy (kind
    "order", configs.proxy.corruption "train") rebuilt to act with `corruption_gate` = gate; its
    spec records the gate. The gate changes execution only, so the saved params serve as they
    are. ValueError when no loaded method is such a policy (the gate would change nothing)."""
    out, gated = dict(loaded), []
    for m, (_, params, spec) in loaded.items():
        proxy_c = (spec.get("configs") or {}).get("proxy")
        if spec.get("kind") != "order" or not isinstance(proxy_c, dict) or proxy_c.get("corruption") != "train":
            continue
        new = json.loads(json.dumps(spec))
        new["configs"]["proxy"]["corruption_gate"] = float(gate)
        new["corruption_gate"] = float(gate)      # outside configs: eval.py's JSON keeps it
        out[m] = (_build(new, f"{m} (spec.json with corruption_gate {gate:g})"), params, new)
        gated.append(m)
    if not gated:
        raise ValueError(f"no noise-aware ORDER policy among methods {', '.join(loaded)} (kind "
                         "'order' with configs.proxy.corruption 'train'); the gate applies to those only")
    return out
