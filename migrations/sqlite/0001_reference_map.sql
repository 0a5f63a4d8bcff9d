-- Sites, runs and reference images. Times are microseconds since the Unix
-- epoch (UTC); unsigned values are stored in BIGINT and checked by the service.
CREATE TABLE sites (
    id            TEXT PRIMARY KEY,
    name          TEXT NOT NULL,
    created_at_us BIGINT NOT NULL
);

CREATE TABLE runs (
    site_id       TEXT NOT NULL REFERENCES sites (id),
    run_id        TEXT NOT NULL,
    created_at_us BIGINT NOT NULL,
    PRIMARY KEY (site_id, run_id)
);

CREATE TABLE reference_images (
    id             TEXT PRIMARY KEY,
    site_id        TEXT NOT NULL,
    run_id         TEXT NOT NULL,
    frame_index    BIGINT NOT NULL,
    x              DOUBLE PRECISION NOT NULL,
    y              DOUBLE PRECISION NOT NULL,
    yaw            DOUBLE PRECISION NOT NULL,
    captured_at_us BIGINT NOT NULL,
    width          BIGINT NOT NULL,
    height         BIGINT NOT NULL,
    format         TEXT NOT NULL,
    blob_key       TEXT NOT NULL,
    created_at_us  BIGINT NOT NULL,
    FOREIGN KEY (site_id, run_id) REFERENCES runs (site_id, run_id),
    UNIQUE (site_id, run_id, frame_index)
);

CREATE INDEX reference_images_blob_key ON reference_images (blob_key);
