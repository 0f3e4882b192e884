"""Per-vertex semantic region labels stored in generated model files.

Written under the extra key ``avatarkit_regions`` (one int per vertex) so that synthetic
subjects can be textured by part. Official model files do not have the key.
"""

#: Label of each region, as stored in ``avatarkit_regions``.
REGIONS: dict[str, int] = {
    "skin": 0,
    "hair": 1,  # scalp, where hair grows
    "eyes": 2,  # eyeballs
    "lips": 3,
    "clothing": 4,  # clothing or the cut torso/neck base
    "teeth": 5,
    "eyebrows": 6,
    "mouth": 7,  # mouth interior: tongue, gums
}

#: The extra key under which generated files store the labels.
REGIONS_KEY = "avatarkit_regions"
