-- Recorded sessions: one MCAP file each (recordings/<id>.mcap), written by server.recording.
-- Times are ISO-8601 UTC text ("2026-12-12T17:45:01.123Z"); *_ns columns are capture times in
-- integer nanoseconds (the log_time of the frame messages). JSON columns hold JSON text.
CREATE TABLE sessions (
    id               TEXT PRIMARY KEY,            -- sortable: 20261212-174501-sim1-ab12
    robot_id         TEXT NOT NULL,
    operator         TEXT,
    world            TEXT,
    seed             INTEGER,
    started_at       TEXT NOT NULL,
    ended_at         TEXT,
    duration_s       REAL,                        -- last minus first capture time
    first_capture_ns INTEGER,
    last_capture_ns  INTEGER,
    frames           INTEGER NOT NULL DEFAULT 0,  -- framesets in the file
    bytes            INTEGER NOT NULL DEFAULT 0,  -- size of the MCAP file
    lost_gap         INTEGER NOT NULL DEFAULT 0,  -- frameset seq numbers never received
    lost_overflow    INTEGER NOT NULL DEFAULT 0,  -- received but dropped: recorder queue full
    lost_crash       INTEGER NOT NULL DEFAULT 0,  -- written but in the chunk a crash cut off (lower bound)
    lost_bad         INTEGER NOT NULL DEFAULT 0,  -- received but undecodable (corrupt depth PNG...)
    dropped_other    INTEGER NOT NULL DEFAULT 0,  -- states/sent commands dropped: queue full
    status           TEXT NOT NULL DEFAULT 'recording'
                     CHECK (status IN ('recording', 'complete', 'recovered', 'failed')),
    recovered        INTEGER NOT NULL DEFAULT 0 CHECK (recovered IN (0, 1)),
    path             TEXT NOT NULL,               -- relative to the data directory
    crashed_path     TEXT,                        -- the original truncated file, kept after recovery
    thumbnail        TEXT,                        -- relative path of a small JPEG of a middle frame
    metadata         TEXT NOT NULL DEFAULT '{}',  -- JSON: operator, world, seed, software_version...
    label_histogram  TEXT NOT NULL DEFAULT '{}',  -- JSON: {"-0.3": n, ..., "0.3": n}
    error            TEXT,
    deleted_at       TEXT,                        -- set when moved to the trash
    updated_at       TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);
CREATE INDEX sessions_by_start ON sessions (started_at);
CREATE INDEX sessions_by_status ON sessions (status);
CREATE INDEX sessions_by_robot ON sessions (robot_id, started_at);
