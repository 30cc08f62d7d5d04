"""Schemathesis hooks of scripts/schemathesis.sh (loaded through `hooks` in
schemathesis.toml). Two things, each as narrow as it can be made:

1. Test data. The by-id operations are tested on one resource of each kind
   that the script makes before the run (ids in PILCOD_ST_*): in the
   examples, coverage and fuzzing phases a generated (well-formed) id of a
   GET or POST on /v1/<kind>/{id}… is replaced by that resource's id, so
   those operations reach their validation instead of answering 404. A
   DELETE never gets those ids (one that drew one from the ids schemathesis
   collects from responses gets a fresh random id, a 404): deleting them
   would turn every later request on them into a 404. The stateful phase is
   left alone: there every id comes from a link, i.e. from the response
   that created the resource. Malformed ids (`null`, `0.5`, …) are kept:
   they test the 404 of a bad id.

2. The one relaxation, of ST202 (`positive_data_acceptance`: "a request
   the schema allows must not get a 4xx other than 404/409"). Some of the
   API's rules relate two fields, or a field and a stored resource
   (`state_names` has `state_dim` entries; a rollout's states have the
   dataset's `state_dim` numbers; `sparse.inducing` ≤ `sparse.subset`).
   JSON Schema cannot state them, so a schema-valid request can break them
   and get its 422. Only those rules are relaxed: a 422 is dropped from the
   report when it comes from one of the operations below, its `code` is
   one of the validators' (`invalid_shape`, `invalid_value`, `invalid_spec`,
   `limit_exceeded`, `not_enough_data`; never `invalid_field`, the deserializer's: where the deserializer and
   the schema disagree, the schema is fixed instead) and its message starts
   with one of the fields listed for that operation (the messages name the
   field). The same holds for a rule across one matrix's entries (a
   covariance, a cost's weights: symmetric positive semi-definite), with
   that rule's own two codes (`not_symmetric`, `not_psd`) and only for the
   matrices listed in `MATRICES`. Every other ST202, and every other
   check, is reported.
"""

from __future__ import annotations

import json
import os
import re
import uuid

import schemathesis

# Path segment after /v1/ → PILCOD_ST_* variable of its `{id}`.
_KIND = {
    "datasets": "DATASET",
    "models": "MODEL",
    "policies": "POLICY",
    "experiments": "EXPERIMENT",
    "studies": "STUDY",
    "jobs": "JOB",
}
_UUID = re.compile(r"^[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{12}$")


def _fixed(path: str, name: str) -> str | None:
    """The test-data id for path parameter `name` of `path`, if any."""
    parts = path.strip("/").split("/")
    if len(parts) < 3 or parts[0] != "v1":
        return None
    var = "ROLLOUT" if name == "rollout_id" else _KIND.get(parts[1]) if name == "id" else None
    return os.environ.get(f"PILCOD_ST_{var}") if var else None


def _protected() -> set[str]:
    return {v for k, v in os.environ.items() if k.startswith("PILCOD_ST_") and v}


@schemathesis.hook
def map_case(context, case):
    meta = case.meta
    if meta is not None and str(meta.phase.name) == "stateful":
        return case
    params = case.path_parameters
    if not params:
        return case
    delete = case.operation.method.upper() == "DELETE"
    protected = _protected() if delete else set()
    for name, value in list(params.items()):
        if not isinstance(value, str) or not _UUID.match(value):
            continue
        if delete:
            if value in protected:
                params[name] = str(uuid.uuid4())
        else:
            fixed = _fixed(case.operation.path, name)
            if fixed:
                params[name] = fixed
    return case


# Per operation, the fields whose rules relate them to another field or to
# a stored resource (see 2. above), each with the rule. A key starting with
# `^` is a regex of the whole message instead, for a field with other,
# single-field rules (which the schema states and the run must check).
# Experiments' and studies' rule for full GPs (`options::check_full_gp_size`).
FULL_GP = (
    "with sparse false or null, (initial_rollouts + iterations − 1) × horizon (absent: the "
    "system's) at most --max-training-points: the last model's full GP trains on every earlier rollout"
)
# The sparse settings' one cross-field rule (`SparseOptions::check`).
INDUCING = r"^sparse\.inducing: \d+ inducing inputs exceed the \d+ transitions of sparse\.subset"
CROSS_FIELD: dict[str, dict[str, str]] = {
    "POST /v1/datasets": {
        "state_names": "one name per state: state_dim entries",
        "angle_states": "indices below state_dim, each once",
        "action_bounds": "one bound per action: action_dim entries",
        "position_velocity_pairs": "indices below state_dim, each state in one pair, not an angle",
        "relations": "one per pair (or one for all); terms only on non-angle states",
    },
    "POST /v1/datasets/{id}/rollouts": {
        r"^states\[\d+\]: has \d+ values, the dataset \(state_dim\)": "rows of the dataset's state_dim numbers",
        r"^actions\[\d+\]: has \d+ values, the dataset \(action_dim\)": "rows of the dataset's action_dim numbers",
        r"^actions\[\d+\]\[\d+\]: \S+ is outside the dataset's action_bounds": "within the dataset's action_bounds",
        r"^actions: has \d+ rows but states has \d+": "one row fewer than states",
        r"^transitions\[\d+\]\.(state|action|next_state): has \d+ values, the dataset": "state, action, next_state of the dataset's dimensions",
        r"^transitions\[\d+\]\.action\[\d+\]: \S+ is outside the dataset's action_bounds": "within the dataset's action_bounds",
    },
    "POST /v1/models": {
        r"^sigma_kappa: the standard method reconstructs nothing": "not with method standard",
        "pairs": "indices of the dataset's states; integral/derivative need one (or the dataset's)",
        r"^model: invalid specification: pair \d+: ": "a pair's states against the dataset's (its velocity no angle)",
        "relations": "one per pair; terms on the dataset's non-angle states and actions",
        INDUCING: "at most sparse.subset (absent: its default)",
        r"^dataset_id: the model would see \d+ transitions": "the dataset (or rollout_ids) must hold at least 2 transitions",
        "hyperparameters": "one per GP-modelled state of the dataset, lengthscales per GP input",
    },
    "POST /v1/models/{id}/predict": {
        "input": "a Gaussian over the model's state_dim + action_dim",
        "initial": "a Gaussian over the model's state_dim",
        "actions": "horizon rows of the model's action_dim numbers",
        "policy_id": "a policy over the model's dimensions",
    },
    "POST /v1/policies/optimize": {
        "initial": "a Gaussian over the model's state_dim",
        "cost.target": "the model's state_dim numbers",
        "cost.angles": "angle states of the model",
        "cost.angle": "an angle state of the model",
        "cost.base": "a non-angle state of the model",
        "cost.weights": "state_dim numbers or a state_dim × state_dim matrix",
        "warm_start_policy_id": "a policy of the same structure and dimensions",
    },
    "POST /v1/policies/{id}/act": {
        "state": "the policy's state_dim numbers",
    },
    "POST /v1/experiments": {
        r"^sigma_kappa: the standard method reconstructs nothing": "not with method standard",
        INDUCING: "at most sparse.subset (absent: its default)",
        "relation": "terms on the system's non-angle states and actions",
        r"^sparse: false: the last model would train a full GP on up to \d+ transitions": FULL_GP,
    },
    "POST /v1/studies": {
        INDUCING: "at most sparse.subset (absent: its default)",
        "relations": "terms on the system's non-angle states and actions; none when methods are only standard",
        r"^seeds × methods × sigma_kappa × relations × iterations: ": "the product of five fields at most --max-study-iterations",
        r"^(sigma_kappa|relations): .+ is given twice$": "distinct by meaning (`1e-8` and {\"variance\": 1e-8} are one option)",
        r"^threads \(the machine's cores\): ": "at most the machine's cores (the document is the same on every machine)",
        r"^sparse: false: the last model would train a full GP on up to \d+ transitions": FULL_GP,
    },
}
_VALIDATOR_CODES = {"invalid_shape", "invalid_value", "invalid_spec", "limit_exceeded", "not_enough_data"}

# Per operation, the matrices that must be symmetric positive semi-definite
# (`validate::covariance`): a rule across a matrix's entries, which JSON
# Schema cannot state either. Only the validator's two codes of that rule
# (`not_symmetric`, `not_psd`) are dropped, and only for these fields.
MATRICES: dict[str, list[str]] = {
    "POST /v1/models/{id}/predict": ["initial.cov", "input.cov"],
    "POST /v1/policies/optimize": ["initial.cov", "cost.weights"],
}
_MATRIX_CODES = {"not_symmetric", "not_psd"}
_MATRIX_RULE = r": not (symmetric|positive semi-definite)"


def _error(response) -> tuple[str, str] | None:
    try:
        body = json.loads(response.content)
        return body["error"]["code"], body["error"]["message"]
    except (ValueError, KeyError, TypeError):
        return None


@schemathesis.hook
def filter_failure(context, failure, case, response):
    """False (drop) only for an ST202 that breaks a listed cross-field rule."""
    if getattr(failure, "code", None) != "ST202" or response.status_code != 422:
        return True
    fields = CROSS_FIELD.get(case.operation.label, {})
    error = _error(response)
    if error is None:
        return True
    code, message = error
    if code in _MATRIX_CODES:
        matrices = MATRICES.get(case.operation.label, [])
        return not any(re.match(re.escape(m) + _MATRIX_RULE, message) for m in matrices)
    if code not in _VALIDATOR_CODES:
        return True
    for field in fields:
        # A field name (the message starts with it), or a regex of the whole message.
        rule = field if field.startswith("^") else re.escape(field) + r"(\[\d+\])*[:.\[ ]"
        if re.match(rule, message):
            return False
    return True
