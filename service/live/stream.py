"""Serving one accepted live socket from its session's hub (messages: :mod:`service.live`)."""

from __future__ import annotations

import asyncio
import json

from starlette.websockets import WebSocket, WebSocketDisconnect

from service.live.hub import LiveHubs, Subscriber
from service.live.protocol import CLOSE_NORMAL, LiveOptions
from service.sessions import Session


async def stream(websocket: WebSocket, session: Session, hubs: LiveHubs, options: LiveOptions) -> None:
    """Serve an accepted live socket until the client leaves or the session ends (then close 1000)."""
    subscriber = Subscriber(asyncio.get_running_loop(), options)
    hub, view = hubs.subscribe(session, subscriber)
    credit = [1]  # updates the client may still get unacknowledged (ack mode)
    gone = asyncio.Event()

    async def receive() -> None:
        try:
            while (await websocket.receive())["type"] != "websocket.disconnect":
                credit[0] = 1  # any client message acknowledges; acks do not add up
                subscriber.event.set()
        finally:
            gone.set()
            subscriber.event.set()

    receiver = asyncio.create_task(receive())
    summary = session.scan.summary
    try:
        hello = {
            "type": "hello",
            "session": session.id,
            "state": session.state,
            "frames_integrated": summary.frames - summary.frames_rejected,
            "frames_rejected": summary.frames_rejected,
            "points": summary.points,
            "queue_depth": session.queue_depth,
            "tracking": session.scan.tracking,
            "ack": options.ack,
            "regions_limit": options.regions_limit,
        }
        await websocket.send_text(json.dumps(hello))
        subscriber.event.set()  # what the hub already knows (statistics, regions, the end) goes out at once
        while not gone.is_set():
            await subscriber.event.wait()
            subscriber.event.clear()
            while not gone.is_set() and (not options.ack or credit[0] > 0):
                message = view.next_message(hub.state())
                if message is None:
                    break
                await websocket.send_text(json.dumps(message))
                if options.ack:
                    credit[0] = 0
                if message["type"] == "end":
                    await websocket.close(CLOSE_NORMAL, f"session {message['state']}")
                    return
    except WebSocketDisconnect:  # the client left while we were sending
        pass
    finally:
        receiver.cancel()
        hubs.unsubscribe(hub, subscriber)
