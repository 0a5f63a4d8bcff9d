-- A site's robot camera (intrinsics and mounting), as JSON; NULL for a site created without one. Stage 1
-- uses the two-view geometry where it is set.
ALTER TABLE sites ADD COLUMN camera TEXT;
