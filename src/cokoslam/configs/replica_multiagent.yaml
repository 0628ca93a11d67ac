# ReplicaMultiagent (CP-SLAM / MAGiC-SLAM data, 2 agents, 1200x680): the reference values of
# DESIGN §4-§5. These are the schema defaults, so this file only names the dataset; it is meant for
# a GPU (backend gsplat). On a CPU, use `--set dataset.resize=[300,170]` and fewer iterations.
name: replica_multiagent
dataset:
  kind: replica_multiagent
