"""The one class vocabulary every layer shares: which class names are structure (removed from
evaluation), background (never a reference's candidate, a support surface) and floor."""

from __future__ import annotations

from functools import lru_cache

#: removed from the GT (and, by name, from the prediction) before evaluation: the paper removes
#: walls, floor, ceiling, doors, windows and vents; Replica adds its other structural labels
STRUCTURAL_CLASSES: tuple[str, ...] = (
    "wall", "floor", "ceiling", "door", "window", "vent", "beam", "pillar", "stair", "wall-plug",
    "wall-cabinet-frame", "blinds", "curtain-rod", "undefined", "background", "frame",
)

#: map objects of these classes are background: never a candidate, a support surface
BACKGROUND_CLASSES: frozenset[str] = frozenset(
    {"floor", "wall", "ceiling", "rug", "carpet", "mat", "door", "window", "background"})

#: the floor plane is fitted to objects of these classes
FLOOR_CLASSES: frozenset[str] = frozenset({"floor", "ground", "rug", "carpet", "mat", "floor mat"})


#: a hyphenated compound whose last word is one of these is structure too ("sliding-door",
#: "kitchen-wall", "floor-vent"); one whose *first* word is ("wall-cabinet", "floor-lamp",
#: "window-seat") is the furniture it names, and stays
STRUCTURAL_HEADS: frozenset[str] = frozenset(
    {"wall", "floor", "ceiling", "door", "window", "vent", "beam", "pillar", "stair", "stairs"})


def is_structural(label: str, classes=STRUCTURAL_CLASSES) -> bool:
    """`label` is one of `classes`, or a hyphenated compound whose last word is one of them and
    a structural word (`STRUCTURAL_HEADS`): "sliding-door" is structure, "wall-cabinet",
    "floor-lamp" and "picture-frame" are not."""
    name = str(label).strip().lower().replace("_", "-")
    if name in classes:
        return True
    head = name.rsplit("-", 1)[-1]
    return "-" in name and head in classes and head in STRUCTURAL_HEADS

#: a detector's "I don't know": an object named so is of *unknown* kind, never a mismatch
#: (ScanNet's catch-all classes included: `otherfurniture` holds trash cans, stools, racks)
GENERIC_NAMES: frozenset[str] = frozenset({
    "", "object", "objects", "thing", "things", "item", "items", "stuff", "furniture", "furnishing", "unknown",
    "misc", "miscellaneous", "other", "others", "prop", "otherfurniture", "other furniture", "otherprop",
    "other prop", "otherstructure", "other structure", "clutter", "none", "null", "unlabeled", "unlabelled",
    "unannotated", "something",
})

#: the words people use for one kind of object (British and American, trade and home words);
#: the first word of each entry names the concept. A label *is* a concept when it equals one
#: of its words or ends with one ("red office chair" -> chair); the longest word wins.
CONCEPTS: dict[str, tuple[str, ...]] = {
    "sofa": ("sofa", "couch", "settee", "loveseat", "love seat", "chesterfield", "davenport", "sectional",
             "futon", "divan", "sofa bed", "two seater", "three seater", "2 seater", "3 seater",
             "corner sofa"),
    "chair": ("chair", "armchair", "arm chair", "office chair", "desk chair", "dining chair", "kitchen chair",
              "swivel chair", "recliner", "rocking chair", "seat", "easy chair", "lounge chair"),
    "stool": ("stool", "bar stool", "barstool", "footstool", "foot stool", "ottoman", "pouf", "pouffe", "tabouret"),
    "table": ("table", "coffee table", "dining table", "kitchen table", "end table", "occasional table",
              "console table", "round table", "low table", "tea table", "folding table"),
    "side table": ("side table", "end table", "small table", "lamp table"),
    "desk": ("desk", "writing desk", "office desk", "computer desk", "work desk", "workstation", "study desk",
             "escritoire"),
    "night stand": ("night stand", "nightstand", "bedside table", "bedside cabinet", "bedside", "night table",
                    "nightstand table"),
    "bed": ("bed", "double bed", "single bed", "twin bed", "queen bed", "king bed", "bunk bed", "bedstead",
            "cot", "daybed", "bunk"),
    "cabinet": ("cabinet", "cupboard", "kitchen cabinet", "filing cabinet", "file cabinet", "storage cabinet",
                "wardrobe", "armoire", "closet", "locker", "sideboard", "credenza", "tall cabinet", "drawer",
                "drawer unit", "filing drawers"),
    "dresser": ("dresser", "chest of drawers", "drawers", "drawer", "bureau", "tallboy", "highboy", "chest"),
    "bookshelf": ("bookshelf", "bookcase", "book shelf", "book case", "shelving unit", "shelf unit", "shelves",
                  "shelf", "rack", "shelving"),
    "toilet": ("toilet", "loo", "wc", "water closet", "lavatory", "commode", "toilet bowl", "john", "lav"),
    "sink": ("sink", "basin", "washbasin", "wash basin", "wash-hand basin", "vanity basin", "washstand", "wash stand"),
    "bathtub": ("bathtub", "bath tub", "bath", "tub"),
    "refrigerator": ("refrigerator", "fridge", "fridge freezer", "freezer", "icebox"),
    "television": ("television", "tv", "telly", "tv set", "flat screen", "flatscreen", "television set"),
    "monitor": ("monitor", "computer screen", "display", "computer monitor", "screen"),
    "trash can": ("trash can", "trashcan", "garbage can", "garbage bin", "waste bin", "wastebin", "rubbish bin",
                  "dustbin", "bin", "wastebasket", "waste basket", "waste paper basket", "recycling bin"),
    "counter": ("counter", "countertop", "counter top", "worktop", "kitchen counter", "work surface"),
    "lamp": ("lamp", "floor lamp", "table lamp", "desk lamp", "standard lamp", "reading lamp"),
    "box": ("box", "cardboard box", "crate", "carton", "storage box"),
    "bag": ("bag", "backpack", "rucksack", "handbag", "suitcase", "luggage", "duffel bag", "holdall"),
    "piano": ("piano", "keyboard", "upright piano"),
    "washing machine": ("washing machine", "washer", "dryer", "tumble dryer", "laundry machine"),
    "radiator": ("radiator", "heater"),
    "pillow": ("pillow", "cushion"),
}

#: concepts a detector confuses with each other: related, not the same (a "side table" may be
#: called a nightstand, a stool a chair, a desk a table)
RELATED_CONCEPTS: tuple[frozenset[str], ...] = (
    frozenset({"table", "side table", "desk", "night stand", "counter"}),
    frozenset({"chair", "stool"}),
    frozenset({"cabinet", "dresser", "night stand", "bookshelf", "side table"}),
    frozenset({"television", "monitor"}),
    frozenset({"sink", "bathtub", "counter"}),
    frozenset({"box", "trash can"}),
)

#: kinds that are set into or hung from something else, so that no base of theirs rests on a
#: surface: a sink hangs in its counter by the rim (its basin below the counter top, inside the
#: cabinet under it) or on the wall. Rule 3 of `verify.py` (support) does not apply to a pair
#: whose words name such a kind (`supported: true` in refs.yaml is the default and cannot
#: restore it; `supported: false` excuses any kind everywhere).
MOUNTED_CONCEPTS: frozenset[str] = frozenset({"sink"})

ARTICLES = ("a", "an", "the", "some", "one")


def _normalise(text: str) -> str:
    out = str(text).strip().lower().replace("_", " ").replace("-", " ")
    return " ".join(out.split())


def is_generic(name: str) -> bool:
    """A name that says nothing about the object's kind ("object", "furniture", empty), with or
    without an article ("a furniture": a captioner's wording)."""
    n = _normalise(name)
    for article in ARTICLES:
        if n.startswith(article + " "):
            n = n[len(article) + 1:]
            break
    return n in GENERIC_NAMES or n.replace(" ", "") in GENERIC_NAMES


@lru_cache(maxsize=4096)
def concepts_of(text: str) -> frozenset[str]:
    """The concepts a label or class name names: the concepts of the longest word of
    `CONCEPTS` the text equals or ends with ("bedside table" -> night stand, not table; "red
    office chair" -> chair). Empty when it names none."""
    n = _normalise(text)
    if not n:
        return frozenset()
    found = _longest_word(n)
    if not found:           # a plural the table lists in the singular ("cabinets", "bookshelves")
        for plural, singular in (("ves", "f"), ("ies", "y"), ("es", ""), ("s", "")):
            if n.endswith(plural) and len(n) > len(plural) + 2:
                found = _longest_word(n[: -len(plural)] + singular)
                if found:
                    break
    return found


def _longest_word(n: str) -> frozenset[str]:
    best, found = 0, set()
    for concept, words in CONCEPTS.items():
        for w in words:
            if n == w or n.endswith(" " + w):
                if len(w) > best:
                    best, found = len(w), {concept}
                elif len(w) == best:
                    found.add(concept)
    return frozenset(found)


def is_mounted(label: str) -> bool:
    """Does the label name a kind of `MOUNTED_CONCEPTS` ("kitchen sink", "wash basin")?"""
    return bool(concepts_of(label) & MOUNTED_CONCEPTS)


def relation(label: str, name: str) -> str:
    """How a reference label and a map object's name relate, by words alone:
    `same` (one concept), `related` (concepts a detector confuses), `unknown` (the name is
    generic: it says nothing), `different` (two known, unrelated concepts), or `open` (either
    names no concept listed here: the embedding decides)."""
    if is_generic(name):
        return "unknown"
    a, b = concepts_of(label), concepts_of(name)
    if not a or not b:
        return "open"
    if a & b:
        return "same"
    if any(a & g and b & g for g in RELATED_CONCEPTS):
        return "related"
    return "different"
