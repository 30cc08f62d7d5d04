-- Studies (see migrations/sqlite/20261212000002_studies.sql).

CREATE TABLE studies (
    id                      TEXT COLLATE "C" PRIMARY KEY NOT NULL,
    spec                    TEXT NOT NULL,
    summary                 TEXT,
    job_id                  TEXT COLLATE "C" REFERENCES jobs(id),
    created_at              TEXT COLLATE "C" NOT NULL,
    updated_at              TEXT COLLATE "C" NOT NULL
);

CREATE TABLE study_figures (
    study_id                TEXT COLLATE "C" NOT NULL REFERENCES studies(id) ON DELETE CASCADE,
    name                    TEXT COLLATE "C" NOT NULL,
    svg                     TEXT NOT NULL,
    PRIMARY KEY (study_id, name)
);
