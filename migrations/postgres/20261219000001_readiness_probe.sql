-- The row readiness writes and rolls back (see migrations/sqlite).

CREATE TABLE readiness_probe (
    id                      BIGINT PRIMARY KEY NOT NULL CHECK (id = 1),
    checked_at              TEXT NOT NULL
);
