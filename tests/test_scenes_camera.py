"""Front-camera renderer: road below the horizon, sky above, a vehicle drawn where its box projects."""
import numpy as np

from scenes.camera import CameraModel, box_corners_3d, project_points, render_frame
from scenes.roadmap import build_road_rasters
from scenes.synthetic import straight_road_scene


def render(scene, camera, poses, sizes):
    rasters = build_road_rasters(scene)
    return render_frame(rasters, np.zeros(3), poses, sizes, camera.intrinsics(), camera.camera_to_ego(),
                        camera.width, camera.height)


def test_vehicle_ahead_is_drawn_where_its_box_projects():
    camera = CameraModel(width=256, height=128)
    scene = straight_road_scene(camera=camera)
    car = np.array([[20.0, 0.0, 0.0]])
    size = np.array([[5.0, 2.0]])
    empty = render(scene, camera, np.zeros((0, 3)), np.zeros((0, 2)))
    with_car = render(scene, camera, car, size)
    assert empty.dtype == np.uint8 and empty.shape == (128, 256, 3)
    pixels, depth = project_points(box_corners_3d(car, size)[0], camera.intrinsics(), camera.camera_to_ego())
    assert depth.min() > 0
    (u0, v0), (u1, v1) = np.floor(pixels.min(axis=0)).astype(int), np.ceil(pixels.max(axis=0)).astype(int)
    changed = np.any(with_car != empty, axis=-1)
    inside = changed[max(v0, 0):v1 + 1, max(u0, 0):u1 + 1]
    assert inside.mean() > 0.6  # the projected box is painted
    outside = changed.copy()
    outside[max(v0 - 1, 0):v1 + 2, max(u0 - 1, 0):u1 + 2] = False
    assert not outside.any()  # and nothing else
    assert abs((u0 + u1) / 2 - 128) < 6  # straight ahead = image centre column


def test_road_ground_and_sky():
    camera = CameraModel(width=128, height=64)
    scene = straight_road_scene(camera=camera, lanes=((0.0, 0.0),))
    image = render(scene, camera, np.zeros((0, 3)), np.zeros((0, 2))).astype(int)
    bottom_centre, bottom_corner, top = image[-2, 64], image[-2, 2], image[1, 64]
    assert abs(bottom_centre[0] - bottom_centre[1]) < 10  # grey asphalt under the ego
    assert bottom_corner[1] > bottom_corner[0] + 20  # green verge beside a single 4 m lane
    assert top[2] > top[0] + 40  # blue sky
