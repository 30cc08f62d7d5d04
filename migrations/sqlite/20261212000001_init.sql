-- pilcod schema v1. Numeric arrays are stored as little-endian f64 blobs
-- (row-major, with their shape in explicit columns); specifications and
-- results as JSON text. Timestamps are RFC 3339 text (UTC); lease deadlines
-- are integer milliseconds since the Unix epoch so that comparisons are exact.

CREATE TABLE datasets (
    id                      TEXT PRIMARY KEY NOT NULL,
    name                    TEXT NOT NULL,
    state_dim               INTEGER NOT NULL CHECK (state_dim > 0),
    action_dim              INTEGER NOT NULL CHECK (action_dim >= 0),
    dt                      REAL NOT NULL CHECK (dt > 0),
    -- JSON: {"state_names": [...], "angle_states": [...], "action_bounds": [...],
    --        "position_velocity_pairs": [[p, v], ...]}
    spec                    TEXT NOT NULL,
    created_at              TEXT NOT NULL
);

CREATE TABLE rollouts (
    id                      TEXT PRIMARY KEY NOT NULL,
    dataset_id              TEXT NOT NULL REFERENCES datasets(id) ON DELETE CASCADE,
    -- 'trajectory': states has T + 1 rows, actions T rows, next_states NULL.
    -- 'transitions': states, actions, next_states all have n rows.
    kind                    TEXT NOT NULL CHECK (kind IN ('trajectory', 'transitions')),
    n_transitions           INTEGER NOT NULL CHECK (n_transitions >= 0),
    states                  BLOB NOT NULL,
    actions                 BLOB NOT NULL,
    next_states             BLOB,
    -- Which experiment (if any) produced it, and at which iteration.
    source                  TEXT,
    created_at              TEXT NOT NULL
);
CREATE INDEX rollouts_by_dataset ON rollouts(dataset_id, created_at, id);

CREATE TABLE jobs (
    id                      TEXT PRIMARY KEY NOT NULL,
    kind                    TEXT NOT NULL,
    status                  TEXT NOT NULL CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    payload                 TEXT NOT NULL,
    result                  TEXT,
    error                   TEXT,
    -- JSON {"stage", "step", "of", "value"}
    progress                TEXT,
    attempts                INTEGER NOT NULL DEFAULT 0,
    max_attempts            INTEGER NOT NULL,
    cancel_requested        INTEGER NOT NULL DEFAULT 0,
    lease_owner             TEXT,
    lease_expires_at_ms     INTEGER,
    created_at              TEXT NOT NULL,
    started_at              TEXT,
    finished_at             TEXT,
    updated_at              TEXT NOT NULL
);
CREATE INDEX jobs_queue ON jobs(status);
CREATE INDEX jobs_leases ON jobs(status, lease_expires_at_ms);

CREATE TABLE models (
    id                      TEXT PRIMARY KEY NOT NULL,
    dataset_id              TEXT NOT NULL REFERENCES datasets(id) ON DELETE CASCADE,
    method                  TEXT NOT NULL,
    -- Status is derived: ready when params is set, else from the job.
    -- JSON: the validated request (pairs, sigma_kappa, sparse, training, rollout_ids)
    spec                    TEXT NOT NULL,
    -- JSON: the fitted model's parameters (hyperparameters per output, Σ_κ, …)
    params                  TEXT,
    metrics                 TEXT,
    job_id                  TEXT REFERENCES jobs(id),
    created_at              TEXT NOT NULL,
    updated_at              TEXT NOT NULL
);
CREATE INDEX models_by_dataset ON models(dataset_id);

CREATE TABLE policies (
    id                      TEXT PRIMARY KEY NOT NULL,
    model_id                TEXT REFERENCES models(id) ON DELETE SET NULL,
    kind                    TEXT NOT NULL,
    -- JSON: the policy's structure and parameters
    params                  TEXT NOT NULL,
    -- JSON: predicted cost per step and optimiser summary
    summary                 TEXT,
    job_id                  TEXT REFERENCES jobs(id),
    created_at              TEXT NOT NULL
);

CREATE TABLE experiments (
    id                      TEXT PRIMARY KEY NOT NULL,
    -- Status is the job's.
    spec                    TEXT NOT NULL,
    dataset_id              TEXT REFERENCES datasets(id),
    report                  TEXT,
    plot_svg                TEXT,
    job_id                  TEXT REFERENCES jobs(id),
    created_at              TEXT NOT NULL,
    updated_at              TEXT NOT NULL
);
