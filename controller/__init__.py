"""headsync controller: audio -> features -> regressor -> motion filter -> mapping -> driver."""
