-- The plan of a watch's read-back page (src/storage/detections.rs list_stored_after) on 500 000 stored changes,
-- the cursor halfway: without and with the redundant created_at_us >= $7 that gives the index range.
-- psql -h 127.0.0.1 -U postgres -d test -f benches/read_back_plan.sql (a scratch schema, dropped at the end)
DROP SCHEMA IF EXISTS plan_check CASCADE;
CREATE SCHEMA plan_check;
SET search_path = plan_check;
CREATE TABLE detections (id TEXT PRIMARY KEY, site_id TEXT NOT NULL, x DOUBLE PRECISION NOT NULL, y DOUBLE PRECISION NOT NULL,
  captured_at_us BIGINT NOT NULL, created_at_us BIGINT NOT NULL, frame_confidence DOUBLE PRECISION NOT NULL, record TEXT NOT NULL);
CREATE INDEX detections_site_created ON detections (site_id, created_at_us, id);
INSERT INTO detections SELECT md5(i::text), 'lab', 1, 1, i, i * 1000, 0.9, '{}' FROM generate_series(1, 500000) i;
ANALYZE detections;
EXPLAIN (ANALYZE, COSTS OFF, TIMING OFF) SELECT record FROM detections WHERE site_id = 'lab' AND frame_confidence >= 0 AND x >= -1e6 AND x <= 1e6 AND y >= -1e6 AND y <= 1e6
  AND (created_at_us > 250000000 OR (created_at_us = 250000000 AND id > '')) ORDER BY created_at_us, id LIMIT 200;
EXPLAIN (ANALYZE, COSTS OFF, TIMING OFF) SELECT record FROM detections WHERE site_id = 'lab' AND frame_confidence >= 0 AND x >= -1e6 AND x <= 1e6 AND y >= -1e6 AND y <= 1e6
  AND created_at_us >= 250000000 AND (created_at_us > 250000000 OR (created_at_us = 250000000 AND id > '')) ORDER BY created_at_us, id LIMIT 200;
DROP SCHEMA plan_check CASCADE;
