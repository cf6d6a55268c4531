"""pickbrain: retrieval-augmented RL path planning for fruit-picking robot arms."""
