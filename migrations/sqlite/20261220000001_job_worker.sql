-- Which worker ran (or runs) a job's latest attempt: `host/pid.pool/wN`,
-- set when it claims the job and kept after the job ends (`lease_owner` is
-- cleared then), so a job's history names the machine and process that
-- produced its result.

ALTER TABLE jobs ADD COLUMN worker TEXT;
