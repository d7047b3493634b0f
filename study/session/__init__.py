"""A participant's session: the steps it goes through, in order, stored server-side.

* :mod:`study.session.steps` — the step order, one table (:data:`~study.session.steps.STEPS`);
* :mod:`study.session.flow` — :class:`~study.session.flow.Flow`, the state machine over the
  database (one transaction per step), and :func:`~study.session.flow.server_start`;
* :mod:`study.session.trials` — :func:`~study.session.trials.run_next_trial`: prepare, start,
  run and commit the session's next trial;
* :mod:`study.session.views` — what a page sees of a session (frozen snapshots);
* :mod:`study.session.seeds` — every seed of a session, from the study seed and the code;
* :mod:`study.session.owners` — which process runs a trial (runner leases), and whether it
  still does.

Nothing is imported here: :mod:`study.models` builds its state CHECK constraint from the step
table, so importing the steps must not pull in the flow (which imports the models).
"""
