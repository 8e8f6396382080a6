"""The paper's estimators and the state that runs them for every domain of a host."""
