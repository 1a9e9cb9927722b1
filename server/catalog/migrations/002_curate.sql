-- Curation (server.curate, server.datasets): non-destructive session edits and built datasets.
-- Edits address frames by their index in the recording (0..frames-1), half-open [start_frame, end_frame).
-- Undo/redo is a linear history per session: `pos` orders a session's edits; undo marks the
-- highest active edit 'undone', redo re-activates the lowest undone one, and a new edit drops
-- the undone ones (the redo history), like any editor.
CREATE TABLE edits (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    session_id  TEXT NOT NULL REFERENCES sessions (id) ON DELETE CASCADE,
    pos         INTEGER NOT NULL,
    kind        TEXT NOT NULL CHECK (kind IN ('trim', 'exclude', 'relabel')),
    start_frame INTEGER NOT NULL CHECK (start_frame >= 0),
    end_frame   INTEGER NOT NULL,
    angular     REAL,                                -- relabel only: the steering level
    note        TEXT NOT NULL DEFAULT '',
    state       TEXT NOT NULL DEFAULT 'active' CHECK (state IN ('active', 'undone')),
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    CHECK (end_frame > start_frame),
    CHECK ((kind = 'relabel') = (angular IS NOT NULL)),
    UNIQUE (session_id, pos)
);
CREATE INDEX edits_by_session ON edits (session_id, state, pos);

-- Built datasets: immutable folders datasets/<id>/ (see docs/curate.md). A row exists only for a
-- dataset whose folder was completely written (the build writes into tmp/ and renames).
CREATE TABLE datasets (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL DEFAULT '',
    hash        TEXT NOT NULL,                       -- sha256 over arrays, labels and splits
    frames      INTEGER NOT NULL,
    path        TEXT NOT NULL,                       -- relative to the data directory
    card        TEXT NOT NULL,                       -- JSON: the dataset card (card.json)
    created_at  TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE INDEX datasets_by_hash ON datasets (hash);

-- Which sessions a dataset was built from (no foreign key: a dataset outlives a purged session).
CREATE TABLE dataset_sessions (
    dataset_id  TEXT NOT NULL REFERENCES datasets (id) ON DELETE CASCADE,
    session_id  TEXT NOT NULL,
    position    INTEGER NOT NULL,
    frames      INTEGER NOT NULL,
    PRIMARY KEY (dataset_id, session_id)
);
CREATE INDEX dataset_sessions_by_session ON dataset_sessions (session_id);
