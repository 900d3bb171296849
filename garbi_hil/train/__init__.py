"""The fast trainer: compiled OLPOMDP runs, spread over cores, and their results."""
