-- Which worker ran a job's latest attempt (see migrations/sqlite).

ALTER TABLE jobs ADD COLUMN worker TEXT;
