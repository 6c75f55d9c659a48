"""Delay measurement and forecasting: ICMP/UDP probers, traces, AR and baseline predictors, delay injector."""
