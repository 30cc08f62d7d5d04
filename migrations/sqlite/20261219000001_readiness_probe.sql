-- One row that readiness (`GET /readyz`) writes inside a transaction it
-- rolls back, to learn that the database takes writes (a read-only file
-- answers reads but fails every write).

CREATE TABLE readiness_probe (
    id                      INTEGER PRIMARY KEY NOT NULL CHECK (id = 1),
    checked_at              TEXT NOT NULL
);
