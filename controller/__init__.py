"""headsync controller: audio -> features -> regressor -> motion filter -> head mapping -> driver."""
