# A lab cluster: connect to a running scheduler (see deploy/). The output store must be on a file system
# that every worker can write (pass 2 writes V from the workers).
btfdist:
  compress:
    k: 120
    split-every: 4
  cluster:
    scheduler-file: ~/btfdist-scheduler.json
    timeout: 30
