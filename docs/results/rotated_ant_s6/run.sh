#!/usr/bin/env bash
# Session 6: the RotatedAnt rows of docs/DEPLOY.md (paper-source, rand2x300): run_task.sh
# with the files named NAME_sSEED. (Their first run, paper-source, wrote no checkpoint.)
# usage: run.sh NAME ACTIONS HORIZON SEQUENCES ROLLOUTS [SEED]
TASK=rotated-ant PREFIX= exec "$(dirname "$0")/run_task.sh" "$@"
