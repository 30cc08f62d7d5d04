-- The checkpoint of an experiment in progress (JSON: the learning loop's
-- state after its last finished iteration), written by the job holding the
-- experiment after every iteration, so a requeued job continues from it.
-- Cleared when the experiment's result is stored.

ALTER TABLE experiments ADD COLUMN checkpoint TEXT;
