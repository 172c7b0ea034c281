"""Data: object splits, views and support sets, few-shot episodes, augmentations, batching, BOP folders."""
