"""Automated DAgger: roll out, record, aggregate, retrain and score, iteration by iteration.

It sits above the learning, dataset and closed-loop layers it drives (:mod:`server.dagger.loop`),
and runs as the job kind ``dagger`` (:mod:`server.dagger.worker`).
"""
