"""The behaviour-policy zoo: SB3 training jobs that produce the policies behind every generated
dataset. ``config`` (a job's settings and run folder), ``envs`` (its environments: the task
factory's plus Atari's training signals), ``evaluation`` (measured through the one evaluator),
``job`` (training, checkpoints, resume), ``replay`` (medium-replay), ``park`` (portable runs),
``ship`` (shipped policies and their README), ``reference`` (measured reference scores) and
``commands`` (the ``pldt-bench policies`` commands)."""
