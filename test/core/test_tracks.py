"""Track chaining: stable ids, one observation per (track, image), no merges."""

from pv_thermal_matcher.core.tracks import TrackBook
from pv_thermal_matcher.core.types import TieKind

P = TieKind.POINT


def test_first_match_starts_a_track_with_both_observations():
    book = TrackBook()
    book.add_image(10)
    obs = book.link(10, ('p', 3), (1.0, 2.0), 20, ('p', 7), (3.0, 4.0), P)
    assert [(o.track_id, o.stamp_ns, o.u_px) for o in obs] == [(0, 10, 1.0), (0, 20, 3.0)]
    assert book.track_of(10, ('p', 3)) == book.track_of(20, ('p', 7)) == 0


def test_a_later_match_extends_the_track_with_the_same_id():
    book = TrackBook()
    book.add_image(10)
    book.link(10, ('p', 3), (1, 2), 20, ('p', 7), (3, 4), P)
    obs = book.link(20, ('p', 7), (3, 4), 30, ('p', 1), (5, 6), P)
    assert [(o.track_id, o.stamp_ns) for o in obs] == [(0, 30)]
    # The same link again, or through another neighbour, adds nothing.
    assert book.link(10, ('p', 3), (1, 2), 30, ('p', 1), (5, 6), P) == []


def test_tracks_are_never_merged_and_never_doubled_in_an_image():
    book = TrackBook()
    book.add_image(10)
    book.link(10, ('p', 1), (0, 0), 20, ('p', 1), (0, 0), P)  # track 0
    book.link(10, ('p', 2), (9, 9), 20, ('p', 2), (9, 9), P)  # track 1
    # Image 30: feature 5 joins track 0 ...
    assert book.link(20, ('p', 1), (0, 0), 30, ('p', 5), (0, 0), P)[0].track_id == 0
    # ... then a match would put it in track 1 too (a merge): refused.
    assert book.link(20, ('p', 2), (9, 9), 30, ('p', 5), (0, 0), P) == []
    # ... and track 0 cannot get a second feature in image 30.
    assert book.link(10, ('p', 1), (0, 0), 30, ('p', 6), (1, 1), P) == []
    assert book.conflicts == 2


def test_forgotten_images_take_no_links_and_ids_keep_counting():
    book = TrackBook()
    book.add_image(10)
    book.link(10, ('p', 1), (0, 0), 20, ('p', 1), (0, 0), P)
    book.forget(10)
    assert book.link(10, ('p', 2), (0, 0), 20, ('p', 2), (0, 0), P) == []
    book.add_image(30)
    obs = book.link(30, ('p', 4), (0, 0), 20, ('p', 9), (0, 0), P)
    assert obs[0].track_id == 1


def test_a_pair_of_two_stored_images_extends_whichever_feature_has_a_track():
    book = TrackBook()
    book.add_image(10)
    book.link(10, ('p', 1), (0, 0), 30, ('p', 4), (2, 2), P)  # track 0 in images 10 and 30
    book.add_image(20)
    # A pair (20, 30) accepted later: 20's feature has no track, 30's has: 20 joins track 0.
    obs = book.link_stored(20, ('p', 9), (1, 1), 30, ('p', 4), (2, 2), P)
    assert [(o.track_id, o.stamp_ns) for o in obs] == [(0, 20)]
    # The other way round: a's feature has the track.
    obs = book.link_stored(10, ('p', 1), (0, 0), 40, ('p', 2), (3, 3), P)
    assert obs == []  # image 40 is unknown (never added, or forgotten): nothing recorded
    book.add_image(40)
    assert [(o.track_id, o.stamp_ns) for o in
            book.link_stored(10, ('p', 1), (0, 0), 40, ('p', 2), (3, 3), P)] == [(0, 40)]
    # Neither has a track: a new one with both observations.
    assert len(book.link_stored(20, ('p', 5), (0, 0), 40, ('p', 6), (0, 0), P)) == 2
