"""The behaviour-policy zoo: SB3 training jobs that produce the policies behind every generated
dataset (``train``), and the ``pldt-bench policies`` commands (``cli``)."""
