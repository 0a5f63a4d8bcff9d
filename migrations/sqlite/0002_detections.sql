-- Reference descriptors (computed at registration, stored as blobs) and
-- detection results. A reference registered while no descriptor model was
-- configured has no descriptor blob; detection computes its descriptors then.
ALTER TABLE reference_images ADD COLUMN descriptor_key TEXT;
CREATE INDEX reference_images_descriptor_key ON reference_images (descriptor_key);

-- One row per answered detection. The columns are what queries filter on;
-- `record` is the whole result as JSON (regions, stages, timings, models).
-- reference_id is not a foreign key: a detection outlives the run it used.
CREATE TABLE detections (
    id               TEXT PRIMARY KEY,
    site_id          TEXT NOT NULL REFERENCES sites (id),
    x                DOUBLE PRECISION NOT NULL,
    y                DOUBLE PRECISION NOT NULL,
    captured_at_us   BIGINT NOT NULL,
    created_at_us    BIGINT NOT NULL,
    reference_id     TEXT NOT NULL,
    frame_confidence DOUBLE PRECISION NOT NULL,
    live_key         TEXT NOT NULL,
    mask_key         TEXT NOT NULL,
    probability_key  TEXT NOT NULL,
    record           TEXT NOT NULL
);
CREATE INDEX detections_site_time ON detections (site_id, captured_at_us);
CREATE INDEX detections_live_key ON detections (live_key);
CREATE INDEX detections_mask_key ON detections (mask_key);
CREATE INDEX detections_probability_key ON detections (probability_key);
