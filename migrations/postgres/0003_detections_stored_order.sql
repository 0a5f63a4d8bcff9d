-- Watching a site's changes replays those stored after a cursor, in the order they were stored.
CREATE INDEX detections_site_created ON detections (site_id, created_at_us, id);
