"""Print the batch job script that btfdist would submit for a config's ``cluster.jobqueue`` section.

    python deploy/job-script.py configs/slurm-gpu.yaml

Nothing is submitted: read the script (the #SBATCH / #PBS directives, the environment lines, the
``python -m btfdist.runtime.cuda_worker`` line with its memory limits) before the first real job.
"""

import sys


from btfdist.runtime.jobqueue import jobqueue_script

if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] in ("-h", "--help"):
        print(__doc__.strip())
        sys.exit(0 if len(sys.argv) == 2 else 2)
    print(jobqueue_script(sys.argv[1]))
