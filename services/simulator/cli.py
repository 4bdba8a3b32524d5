"""``trepang sim``: run the simulated vehicle; ``trepang sim dataset``: export a PASCAL VOC dataset."""

from __future__ import annotations

import argparse

from shared.cli_options import add_vehicle_id_options, zenoh_endpoint


def _run_sim(args: argparse.Namespace) -> int:
    from services.simulator import service

    argv: list[str] = []
    for flag, value in (("--seed", args.seed), ("--speedup", args.speedup), ("--camera-hz", args.camera_hz),
                        ("--frame", args.frame), ("--push-rate", args.push_rate),
                        ("--start-near", args.start_near), ("--start-altitude", args.start_altitude),
                        ("--log-level", args.log_level), ("--boot-critical", args.boot_critical),
                        ("--origin-delay", args.origin_delay), ("--prearm-failure", args.prearm_failure)):
        if value is not None:
            argv += [flag, str(value)]
    for flag, value in (("--start-depth", args.start_depth), ("--seabed-depth", args.seabed_depth),
                        ("--cage-size", args.cage_size), ("--lockstep-lead", args.lockstep_lead),
                        ("--lockstep-timeout", args.lockstep_timeout)):
        if value is not None:
            argv += [flag, str(value)]
    if args.vehicle_id is not None:
        argv += ["--vehicle-id", args.vehicle_id]
    for endpoint in args.mavlink or []:
        argv += ["--mavlink", endpoint]
    for endpoint in args.router or []:
        argv += ["--router", endpoint]
    for mode in args.refuse_mode or []:
        argv += ["--refuse-mode", mode]
    for flag, on in (("--no-camera", args.no_camera), ("--down-camera", args.down_camera),
                     ("--no-currents", args.no_currents), ("--pushes", args.pushes), ("--no-bus", args.no_bus),
                     ("--no-boot-banner", args.no_boot_banner), ("--no-dvl", args.no_dvl),
                     ("--lockstep", args.lockstep)):
        if on:
            argv.append(flag)
    return service.main(argv)


def _run_dataset(args: argparse.Namespace) -> int:
    from services.simulator import dataset

    return dataset.main(args)


def register(sub) -> None:
    from services.simulator.service import add_sim_arguments

    parser = sub.add_parser(
        "sim", help="run the simulated BlueROV2 (ArduSub MAVLink on tcp:127.0.0.1:5760) or export a dataset",
        description="Run Trepang's simulated vehicle: a BlueROV2 that speaks MAVLink as ArduSub does, over a "
                    "15 m x 15 m net cage of sea cucumbers, urchins and scallops, publishing its camera on the bus. "
                    "Started alone (no router) it serves MAVLink all the same and joins a router started later. "
                    "`trepang sim dataset --help` for the PASCAL VOC export.")
    add_sim_arguments(parser)
    add_vehicle_id_options(parser)
    parser.add_argument("--router", action="append", metavar="ENDPOINT", type=zenoh_endpoint,
                        help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable). With no router there, "
                             "MAVLink is served all the same and the router is joined when it starts")
    parser.add_argument("--log-level", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    parser.set_defaults(func=_run_sim)
    inner = parser.add_subparsers(dest="sim_command", metavar="{dataset}")
    ds = inner.add_parser("dataset", help="render a PASCAL VOC dataset (URPC format) with domain randomisation",
                          description="Render N images of randomised scenes and write a PASCAL VOC folder: "
                                      "JPEGImages/, Annotations/*.xml, ImageSets/Main/{train,val,test}.txt.")
    ds.add_argument("--out", required=True, help="output folder (created; must be empty or absent)")
    ds.add_argument("--images", type=int, default=1000, help="number of images (default 1000)")
    ds.add_argument("--seed", type=int, default=0, help="seed: the same seed gives the same dataset")
    ds.add_argument("--split", help="train,val,test fractions (default 0.8,0.1,0.1)")
    ds.add_argument("--images-per-scene", type=int, help="views rendered per generated scene (default 25)")
    ds.add_argument("--min-objects", type=int, help="re-draw a view with fewer labelled objects (default 1)")
    ds.add_argument("--jpeg-quality", type=int, default=90)
    ds.add_argument("--overwrite", action="store_true", help="allow a non-empty output folder")
    ds.add_argument("--min-contrast", type=float, default=None, metavar="LEVELS",
                    help="mark objects rendered with less contrast than this (8-bit grey levels) difficult "
                         "(default 10: below it most organisms cannot be seen, docs/detector.md)")
    ds.add_argument("--close-fraction", type=float, metavar="F",
                    help="fraction of forward views taken close up, as the servo sees its target in a "
                         "capture's last metre (camera 0.25-0.7 m above the sand; default 0)")
    ds.add_argument("--sequence", action="store_true",
                    help="render a video instead: --images consecutive frames of one scene as the vehicle cruises a "
                         "lawnmower survey, all in the test split, for the online counting error (paper 002 eq. 24)")
    ds.add_argument("--fps", type=float, default=10.0, help="with --sequence: frames per second (default 10)")
    ds.add_argument("--speed", type=float, default=0.3, metavar="M_S",
                    help="with --sequence: cruise speed in m/s (default 0.3)")
    ds.set_defaults(func=_run_dataset)
