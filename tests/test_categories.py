"""The category registry: one spec per category, stable class ids, derived tables agree with it,
and dataset seeds that follow the class id, not the order categories are listed in."""

import dataclasses

import pytest

from garverse.core.categories import (CATEGORIES, CATEGORY_SPECS, category_from_class_id, category_spec,
                                      validate_category)
from garverse.garment.style import style_space
from garverse.garment.templates import get_template
from garverse.register.config import registration_config

#: The published class ids: a classifier's output index and a dataset seed component. Changing one
#: silently changes every trained classifier and every dataset, so this table is the contract.
CLASS_IDS = {"dress": 0, "skirt": 1, "coat": 2, "top": 3, "pant": 4}


def test_class_ids_are_stable_and_ordered():
    assert {c: category_spec(c).class_id for c in CATEGORIES} == CLASS_IDS
    assert list(CATEGORIES) == sorted(CLASS_IDS, key=CLASS_IDS.get)
    for c, i in CLASS_IDS.items():
        assert category_from_class_id(i) == c
    with pytest.raises(ValueError, match="class id"):
        category_from_class_id(len(CLASS_IDS))


def test_unknown_category_is_refused_with_the_valid_names():
    with pytest.raises(ValueError, match="dress, skirt, coat, top, pant"):
        validate_category("jumpsuit")


@pytest.mark.parametrize("category", CATEGORIES)
def test_spec_drives_template_style_and_registration(category):
    spec = category_spec(category)
    assert get_template(category).boundary_names == spec.boundaries
    assert style_space(category).names == tuple(p.name for p in spec.style)
    assert spec.companion is None or (spec.companion != category and spec.companion in CATEGORY_SPECS)
    # the companion is worn on the other half of the body
    if spec.companion is not None:
        assert {spec.region, category_spec(spec.companion).region} == {"upper", "lower"} or spec.region == "full"
    assert registration_config(category).nicp.stages  # the schedule the spec names exists
    for p in spec.style:
        assert p.low <= p.default <= p.high, (category, p.name)


def test_a_tee_spec_needs_its_program_constants():
    spec = category_spec("top")
    with pytest.raises(ValueError, match="tee"):
        dataclasses.replace(spec, tee=None)


def test_dataset_seeds_follow_the_class_id_not_the_listing_order():
    from garverse.synth.config import MINI
    from garverse.synth.items import item_seed

    one = dataclasses.replace(MINI, categories=("pant",))
    reordered = dataclasses.replace(MINI, categories=tuple(reversed(CATEGORIES)))
    for cfg in (one, reordered):
        assert item_seed(cfg, "fine", "pant", 3).entropy == item_seed(MINI, "fine", "pant", 3).entropy
        assert item_seed(cfg, "fine", "pant", 3).spawn_key == item_seed(MINI, "fine", "pant", 3).spawn_key
    # the seed sequence's words: (seed, database, class id, index) -- today's datasets unchanged
    assert item_seed(MINI, "fine", "pant", 3).entropy == [MINI.seed, 3, CLASS_IDS["pant"], 3]
