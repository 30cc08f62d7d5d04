-- Studies fan out into child jobs; each finished run stored once
-- (see migrations/sqlite).

ALTER TABLE jobs ADD COLUMN parent_id TEXT COLLATE "C" REFERENCES jobs(id) ON DELETE CASCADE;
CREATE INDEX jobs_parent ON jobs(parent_id);

CREATE TABLE study_runs (
    study_id                TEXT COLLATE "C" NOT NULL REFERENCES studies(id) ON DELETE CASCADE,
    run                     BIGINT NOT NULL,
    record                  TEXT NOT NULL,
    resumed                 BIGINT NOT NULL DEFAULT 0,
    job_id                  TEXT COLLATE "C",
    worker                  TEXT,
    created_at              TEXT COLLATE "C" NOT NULL,
    PRIMARY KEY (study_id, run)
);
