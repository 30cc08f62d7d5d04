-- Studies (POST /v1/studies): many learning loops compared, run as one job.
-- The run files live in a folder while the job runs; the summary and the
-- figures are stored here with the job's success, so they outlive the folder.

CREATE TABLE studies (
    id                      TEXT PRIMARY KEY NOT NULL,
    -- Status is the job's.
    spec                    TEXT NOT NULL,
    -- summary.json, once the study succeeded.
    summary                 TEXT,
    job_id                  TEXT REFERENCES jobs(id),
    created_at              TEXT NOT NULL,
    updated_at              TEXT NOT NULL
);

CREATE TABLE study_figures (
    study_id                TEXT NOT NULL REFERENCES studies(id) ON DELETE CASCADE,
    -- The file name the study wrote, e.g. cost_to_go.svg.
    name                    TEXT NOT NULL,
    svg                     TEXT NOT NULL,
    PRIMARY KEY (study_id, name)
);
