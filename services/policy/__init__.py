"""Policies (observation in, action out), the classical LOS baseline and the policy service."""
