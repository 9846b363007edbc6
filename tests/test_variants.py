"""The table of variant facts: one row per variant, and what is derived from it."""

from __future__ import annotations

from typing import get_args

from engine.variants import (
    ABBREVIATIONS,
    ENCODER_CHOICES,
    ENCODER_KINDS,
    NOVELTY_VARIANTS,
    TABLE,
    VARIANTS,
    Variant,
    dearest_first,
    in_table_order,
)


def test_each_variant_has_one_row_and_its_orders_are_permutations():
    assert get_args(Variant) == VARIANTS == tuple(f.name for f in TABLE)
    assert len(set(VARIANTS)) == len(TABLE)
    assert sorted(f.table_position for f in TABLE) == list(range(len(TABLE)))
    assert sorted(f.cost_rank for f in TABLE) == list(range(len(TABLE)))


def test_the_novelty_variants_and_only_they_train_an_encoder_named_as_themselves():
    assert {f.name for f in TABLE if f.encoder} == set(NOVELTY_VARIANTS) == set(ENCODER_KINDS)
    assert all(f.encoder in (None, f.name) for f in TABLE)
    assert set(ENCODER_KINDS) <= set(ABBREVIATIONS)  # the report labels an encoder by its variant's abbreviation
    assert ENCODER_CHOICES[0] == "own" and ENCODER_CHOICES[-1] == "shared"


def test_the_tables_start_with_the_thesis_columns_and_the_queue_with_the_novelty_search():
    assert in_table_order(VARIANTS)[:3] == ["autoencoder", "pca", "baseline"]
    assert dearest_first(VARIANTS)[:2] == ["autoencoder", "pca"]  # the search, and the autoencoder's training
    assert in_table_order({"ou", "pca", "unknown"}) == dearest_first(["ou", "pca", "unknown"]) == ["pca", "ou"]
