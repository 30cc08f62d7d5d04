-- An experiment's checkpoint (see migrations/sqlite).

ALTER TABLE experiments ADD COLUMN checkpoint TEXT;
