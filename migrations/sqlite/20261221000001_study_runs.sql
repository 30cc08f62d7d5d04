-- Studies fan out (issue 15): a study's job creates one child job per run
-- (kind `study_run`, `parent_id` = the study's job) that any worker, on any
-- machine sharing the database, takes. Each finished run's record is stored
-- here, once (the primary key), in the transaction that completes its child
-- job; the study's job aggregates them into the summary and figures when
-- the last one is in.

ALTER TABLE jobs ADD COLUMN parent_id TEXT REFERENCES jobs(id) ON DELETE CASCADE;
CREATE INDEX jobs_parent ON jobs(parent_id);

CREATE TABLE study_runs (
    study_id                TEXT NOT NULL REFERENCES studies(id) ON DELETE CASCADE,
    -- The run's index in the study's plan (seed-major, as `pilcod study`).
    run                     INTEGER NOT NULL,
    -- The run's record (study::RunRecord, JSON), as a run file holds it.
    record                  TEXT NOT NULL,
    -- 1 if the run continued from a checkpoint of an earlier attempt.
    resumed                 INTEGER NOT NULL DEFAULT 0,
    -- The child job and worker that produced it (NULL: imported from the
    -- run folder of a study begun before studies fanned out).
    job_id                  TEXT,
    worker                  TEXT,
    created_at              TEXT NOT NULL,
    PRIMARY KEY (study_id, run)
);
