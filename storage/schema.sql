-- The sanex catalog. One writing process (the service, or `sanex run`) owns the file.
CREATE TABLE IF NOT EXISTS experiments (
    id          VARCHAR PRIMARY KEY,
    name        VARCHAR,
    spec_hash   VARCHAR NOT NULL,
    spec        JSON NOT NULL,
    created_at  TIMESTAMPTZ NOT NULL,
    tags        VARCHAR[] DEFAULT [],   -- set by PATCH /experiments/{id}, not part of the spec
    notes       VARCHAR DEFAULT ''
);
ALTER TABLE experiments ADD COLUMN IF NOT EXISTS tags VARCHAR[] DEFAULT [];  -- files written before they existed
ALTER TABLE experiments ADD COLUMN IF NOT EXISTS notes VARCHAR DEFAULT '';
CREATE SEQUENCE IF NOT EXISTS run_order;
CREATE TABLE IF NOT EXISTS runs (
    id                VARCHAR PRIMARY KEY,
    queue_order       BIGINT NOT NULL DEFAULT nextval('run_order'),  -- submission order: the queue is FIFO
    experiment_id     VARCHAR,
    variant           VARCHAR NOT NULL,
    seed              BIGINT NOT NULL,
    config            JSON NOT NULL,
    config_hash       VARCHAR NOT NULL,
    status            VARCHAR NOT NULL,
    episodes_done     INTEGER NOT NULL,
    episodes_total    INTEGER NOT NULL,
    attempts          INTEGER NOT NULL,
    max_attempts      INTEGER NOT NULL,
    error             VARCHAR,
    partial           BOOLEAN NOT NULL,
    cancel_requested  BOOLEAN NOT NULL,
    code_version      VARCHAR NOT NULL,
    package_versions  JSON NOT NULL,
    worker            VARCHAR,
    lease_expires_at  TIMESTAMPTZ,
    created_at        TIMESTAMPTZ NOT NULL,
    started_at        TIMESTAMPTZ,
    finished_at       TIMESTAMPTZ,
    updated_at        TIMESTAMPTZ NOT NULL,
    grid_point        JSON DEFAULT '{}'   -- the sweep's config overrides of this run ({}: none)
);
ALTER TABLE runs ADD COLUMN IF NOT EXISTS grid_point JSON DEFAULT '{}';  -- files written before it existed
CREATE TABLE IF NOT EXISTS attempts (
    run_id         VARCHAR NOT NULL,
    attempt        INTEGER NOT NULL,
    worker         VARCHAR,
    first_episode  INTEGER NOT NULL,
    started_at     TIMESTAMPTZ NOT NULL,
    finished_at    TIMESTAMPTZ,
    outcome        VARCHAR,
    error          VARCHAR,
    node           VARCHAR,   -- where the attempt ran: a Ray node id, or the host for the local pool
    PRIMARY KEY (run_id, attempt)
);
ALTER TABLE attempts ADD COLUMN IF NOT EXISTS node VARCHAR;  -- files written before it existed
CREATE TABLE IF NOT EXISTS episodes (
    run_id        VARCHAR NOT NULL,
    episode       INTEGER NOT NULL,
    attempt       INTEGER NOT NULL,
    stored_at     TIMESTAMPTZ NOT NULL,
    seconds       DOUBLE NOT NULL,
    physics_s     DOUBLE NOT NULL,
    decide_s      DOUBLE NOT NULL,
    fit_s         DOUBLE NOT NULL,
    train_losses  DOUBLE[] NOT NULL,
    peak_rss_mb   DOUBLE,             -- the worker process's peak resident memory so far (MiB)
    PRIMARY KEY (run_id, episode)
);
ALTER TABLE episodes ADD COLUMN IF NOT EXISTS peak_rss_mb DOUBLE;  -- files written before it existed
-- The strategy's state after each episode (the last one resumes a run; the others let an
-- evaluation use the encoder a run had at any episode).
CREATE TABLE IF NOT EXISTS checkpoints (
    run_id   VARCHAR NOT NULL,
    episode  INTEGER NOT NULL,
    state    BLOB NOT NULL,
    PRIMARY KEY (run_id, episode)
);
CREATE TABLE IF NOT EXISTS pairs (
    run_id VARCHAR NOT NULL, episode INTEGER NOT NULL, step INTEGER NOT NULL,
    q1 DOUBLE, q2 DOUBLE, q3 DOUBLE, q4 DOUBLE, q5 DOUBLE, q6 DOUBLE, q7 DOUBLE,
    dq1 DOUBLE, dq2 DOUBLE, dq3 DOUBLE, dq4 DOUBLE, dq5 DOUBLE, dq6 DOUBLE, dq7 DOUBLE,
    a1 DOUBLE, a2 DOUBLE, a3 DOUBLE, a4 DOUBLE, a5 DOUBLE, a6 DOUBLE, a7 DOUBLE,
    ee_x DOUBLE, ee_y DOUBLE, ee_z DOUBLE,
    log_density DOUBLE, search_iterations INTEGER, stop_reason VARCHAR
);
CREATE TABLE IF NOT EXISTS control_steps (
    run_id VARCHAR NOT NULL, episode INTEGER NOT NULL, step INTEGER NOT NULL, control_step INTEGER NOT NULL, t DOUBLE NOT NULL,
    q1 DOUBLE, q2 DOUBLE, q3 DOUBLE, q4 DOUBLE, q5 DOUBLE, q6 DOUBLE, q7 DOUBLE,
    dq1 DOUBLE, dq2 DOUBLE, dq3 DOUBLE, dq4 DOUBLE, dq5 DOUBLE, dq6 DOUBLE, dq7 DOUBLE,
    v1 DOUBLE, v2 DOUBLE, v3 DOUBLE, v4 DOUBLE, v5 DOUBLE, v6 DOUBLE, v7 DOUBLE
);
CREATE TABLE IF NOT EXISTS metrics (
    run_id      VARCHAR NOT NULL,
    checkpoint  INTEGER NOT NULL,
    encoder     VARCHAR NOT NULL,
    version     VARCHAR NOT NULL,
    data_key    VARCHAR NOT NULL,
    values      JSON NOT NULL,
    computed_at TIMESTAMPTZ NOT NULL,
    PRIMARY KEY (run_id, checkpoint, encoder)
);
CREATE TABLE IF NOT EXISTS reports (
    experiment_id VARCHAR NOT NULL,
    key           VARCHAR NOT NULL,   -- what was asked (checkpoints), or "figure:<name>:<checkpoints>"
    version       VARCHAR NOT NULL,
    data_key      VARCHAR NOT NULL,   -- which stored episodes it was computed from
    body          BLOB NOT NULL,      -- the report's JSON, or a figure's PNG
    computed_at   TIMESTAMPTZ NOT NULL,
    PRIMARY KEY (experiment_id, key)
);
-- The event log of the server-sent event streams (storage/events.py): one row per change of a
-- run, appended in the transaction that made it, or of an experiment's evaluation; id is the
-- stream's event id.
CREATE SEQUENCE IF NOT EXISTS event_order;
CREATE TABLE IF NOT EXISTS events (
    id             BIGINT PRIMARY KEY,
    experiment_id  VARCHAR,
    run_id         VARCHAR,            -- NULL: an evaluation event
    kind           VARCHAR NOT NULL,   -- 'run' (status, attempts, cancel request), 'episode' (one stored), 'evaluation'
    logged_at      TIMESTAMPTZ NOT NULL,
    data           JSON NOT NULL       -- the run's state after the change (+ an episode's numbers), or the progress
);
ALTER TABLE events ALTER run_id DROP NOT NULL;  -- files written before evaluation events existed
-- The evaluation's jobs (storage/evaluation_queue.py): the stages of an experiment's evaluation, queued,
-- leased and ended like runs; their results go into metrics and reports with their end.
CREATE SEQUENCE IF NOT EXISTS evaluation_order;
CREATE TABLE IF NOT EXISTS evaluation_jobs (
    id                VARCHAR PRIMARY KEY,  -- experiment, stage and what it is of: enqueued once
    queue_order       BIGINT NOT NULL DEFAULT nextval('evaluation_order'),
    experiment_id     VARCHAR NOT NULL,
    stage             VARCHAR NOT NULL,     -- 'run', 'seed', 'shared', 'figures' or 'experiment'
    spec              JSON NOT NULL,
    status            VARCHAR NOT NULL,
    attempts          INTEGER NOT NULL,
    max_attempts      INTEGER NOT NULL,
    error             VARCHAR,
    worker            VARCHAR,
    node              VARCHAR,              -- where the current attempt runs (a Ray node id, or the host)
    lease_expires_at  TIMESTAMPTZ,
    created_at        TIMESTAMPTZ NOT NULL,
    started_at        TIMESTAMPTZ,
    finished_at       TIMESTAMPTZ,
    updated_at        TIMESTAMPTZ NOT NULL
);
CREATE TABLE IF NOT EXISTS evaluation_attempts (
    job_id       VARCHAR NOT NULL,
    attempt      INTEGER NOT NULL,
    worker       VARCHAR,
    node         VARCHAR,
    started_at   TIMESTAMPTZ NOT NULL,
    finished_at  TIMESTAMPTZ,
    outcome      VARCHAR,
    error        VARCHAR,
    PRIMARY KEY (job_id, attempt)
);
