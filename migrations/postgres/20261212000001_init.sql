-- pilcod schema v1 on PostgreSQL: the same tables and columns as
-- migrations/sqlite (same versions; a change to one schema is a migration
-- in both folders), in PostgreSQL's types: INTEGER → BIGINT (the Rust side
-- reads i64), REAL → DOUBLE PRECISION, BLOB → BYTEA. Ids and timestamps
-- stay TEXT (UUID v7, RFC 3339) in the "C" collation, so they compare and
-- sort bytewise as in SQLite (keyset pagination, `updated_since`). Tables
-- whose rows are read in insertion order (`ORDER BY rowid` in SQLite) have
-- an identity column named `rowid`, so the statements are the same.

CREATE TABLE datasets (
    id                      TEXT COLLATE "C" PRIMARY KEY NOT NULL,
    name                    TEXT NOT NULL,
    state_dim               BIGINT NOT NULL CHECK (state_dim > 0),
    action_dim              BIGINT NOT NULL CHECK (action_dim >= 0),
    dt                      DOUBLE PRECISION NOT NULL CHECK (dt > 0),
    spec                    TEXT NOT NULL,
    created_at              TEXT COLLATE "C" NOT NULL
);

CREATE TABLE rollouts (
    rowid                   BIGINT GENERATED ALWAYS AS IDENTITY,
    id                      TEXT COLLATE "C" PRIMARY KEY NOT NULL,
    dataset_id              TEXT COLLATE "C" NOT NULL REFERENCES datasets(id) ON DELETE CASCADE,
    kind                    TEXT NOT NULL CHECK (kind IN ('trajectory', 'transitions')),
    n_transitions           BIGINT NOT NULL CHECK (n_transitions >= 0),
    states                  BYTEA NOT NULL,
    actions                 BYTEA NOT NULL,
    next_states             BYTEA,
    source                  TEXT,
    created_at              TEXT COLLATE "C" NOT NULL
);
CREATE INDEX rollouts_by_dataset ON rollouts(dataset_id, created_at, id);

CREATE TABLE jobs (
    rowid                   BIGINT GENERATED ALWAYS AS IDENTITY,
    id                      TEXT COLLATE "C" PRIMARY KEY NOT NULL,
    kind                    TEXT NOT NULL,
    status                  TEXT NOT NULL CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    payload                 TEXT NOT NULL,
    result                  TEXT,
    error                   TEXT,
    progress                TEXT,
    attempts                BIGINT NOT NULL DEFAULT 0,
    max_attempts            BIGINT NOT NULL,
    cancel_requested        BIGINT NOT NULL DEFAULT 0,
    lease_owner             TEXT,
    lease_expires_at_ms     BIGINT,
    created_at              TEXT COLLATE "C" NOT NULL,
    started_at              TEXT COLLATE "C",
    finished_at             TEXT COLLATE "C",
    updated_at              TEXT COLLATE "C" NOT NULL
);
CREATE INDEX jobs_queue ON jobs(status);
CREATE INDEX jobs_leases ON jobs(status, lease_expires_at_ms);
CREATE INDEX jobs_fifo ON jobs(rowid);

CREATE TABLE models (
    id                      TEXT COLLATE "C" PRIMARY KEY NOT NULL,
    dataset_id              TEXT COLLATE "C" NOT NULL REFERENCES datasets(id) ON DELETE CASCADE,
    method                  TEXT NOT NULL,
    spec                    TEXT NOT NULL,
    params                  TEXT,
    metrics                 TEXT,
    job_id                  TEXT COLLATE "C" REFERENCES jobs(id),
    created_at              TEXT COLLATE "C" NOT NULL,
    updated_at              TEXT COLLATE "C" NOT NULL
);
CREATE INDEX models_by_dataset ON models(dataset_id);

CREATE TABLE policies (
    id                      TEXT COLLATE "C" PRIMARY KEY NOT NULL,
    model_id                TEXT COLLATE "C" REFERENCES models(id) ON DELETE SET NULL,
    kind                    TEXT NOT NULL,
    params                  TEXT NOT NULL,
    summary                 TEXT,
    job_id                  TEXT COLLATE "C" REFERENCES jobs(id),
    created_at              TEXT COLLATE "C" NOT NULL
);

CREATE TABLE experiments (
    id                      TEXT COLLATE "C" PRIMARY KEY NOT NULL,
    spec                    TEXT NOT NULL,
    dataset_id              TEXT COLLATE "C" REFERENCES datasets(id),
    report                  TEXT,
    plot_svg                TEXT,
    job_id                  TEXT COLLATE "C" REFERENCES jobs(id),
    created_at              TEXT COLLATE "C" NOT NULL,
    updated_at              TEXT COLLATE "C" NOT NULL
);
