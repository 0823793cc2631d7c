"""Evaluation of trained policies on the rig (issue 7): scoring of trials (`results`); rollout comes next."""
