//! `DynamixelRobot::read` and `write` allocate nothing, on any thread (DESIGN section 3).
//!
//! A counting global allocator counts every allocation in the process while the cycles
//! run; the servos are in-memory fakes that answer synchronously from fixed buffers (so
//! the only code running is the loop's thread and the bus workers). One test in this
//! binary, so no other test thread allocates meanwhile.

use std::io;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use marta_runtime::boundary::{JointTargets, Robot, SensorFrame};
use marta_runtime::drivers::{DriverOptions, DynamixelRobot};
use marta_runtime::dynamixel::v1::{self, Instruction, InstructionParser, StatusError};

#[path = "support/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::{ALLOCATIONS, COUNTING};

/// Protocol 1.0 servos in memory: each has a 64-byte control table; instructions are
/// answered at once from fixed buffers.
struct FakeBus {
    tables: [[u8; 64]; 256],
    present: [bool; 256],
    parser: InstructionParser,
    out: [u8; 1024],
    out_len: usize,
    out_pos: usize,
}

impl FakeBus {
    fn new(ids: &[u8]) -> Box<Self> {
        let mut b = Box::new(FakeBus {
            tables: [[0; 64]; 256],
            present: [false; 256],
            parser: InstructionParser::new(),
            out: [0; 1024],
            out_len: 0,
            out_pos: 0,
        });
        for &id in ids {
            b.present[usize::from(id)] = true;
            b.tables[usize::from(id)][36..38].copy_from_slice(&2048u16.to_le_bytes());
        }
        b
    }

    fn status(&mut self, id: u8, data_at: Option<(usize, usize)>) {
        let t = self.tables[usize::from(id)];
        let data = match data_at {
            Some((a, l)) if a + l <= 64 => &t[a..a + l],
            _ => &[][..],
        };
        let n = v1::encode_status(&mut self.out[self.out_len..], id, StatusError::NONE, data).unwrap();
        self.out_len += n;
    }
}

impl io::Write for FakeBus {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.out_len = 0;
        self.out_pos = 0;
        let mut input = buf;
        loop {
            let (used, event) = self.parser.feed(input);
            input = &input[used..];
            let Some(Ok(packet)) = event else {
                if event.is_none() {
                    break;
                }
                continue;
            };
            let id = packet.id;
            let Ok(ins) = packet.decode() else { continue };
            // Answers are built after the parser borrow ends: copy what is needed.
            let mut reads = [(0u8, 0usize, 0usize); 32];
            let mut nreads = 0;
            match ins {
                Instruction::Read { address, length } if self.present[usize::from(id)] => {
                    reads[0] = (id, usize::from(address), usize::from(length));
                    nreads = 1;
                }
                Instruction::BulkRead(br) => {
                    for r in br.requests() {
                        if self.present[usize::from(r.id)] && nreads < 32 {
                            reads[nreads] = (r.id, usize::from(r.address), usize::from(r.len));
                            nreads += 1;
                        }
                    }
                }
                Instruction::Write { address, data } if self.present[usize::from(id)] => {
                    let a = usize::from(address);
                    if a + data.len() <= 64 {
                        self.tables[usize::from(id)][a..a + data.len()].copy_from_slice(data);
                    }
                    reads[0] = (id, 0, 0);
                    nreads = 1;
                }
                Instruction::SyncWrite(sw) => {
                    let a = usize::from(sw.address);
                    for (i, d) in sw.entries() {
                        if a + d.len() <= 64 {
                            self.tables[usize::from(i)][a..a + d.len()].copy_from_slice(d);
                            // The servo "moves" to its goal at once.
                            if a == 30 {
                                let goal = [d[0], d[1]];
                                self.tables[usize::from(i)][36..38].copy_from_slice(&goal);
                            }
                        }
                    }
                }
                _ => {}
            }
            for &(rid, a, l) in &reads[..nreads] {
                self.status(rid, (l > 0).then_some((a, l)));
            }
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

impl io::Read for FakeBus {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = (self.out_len - self.out_pos).min(buf.len());
        if n == 0 {
            return Err(io::ErrorKind::TimedOut.into());
        }
        buf[..n].copy_from_slice(&self.out[self.out_pos..self.out_pos + n]);
        self.out_pos += n;
        Ok(n)
    }
}

#[test]
fn read_and_write_allocate_nothing() {
    let cfg = Arc::new(marta_config::load(marta_config::default_config_path()).unwrap());
    let buses: Vec<Box<FakeBus>> = (0..cfg.buses.len())
        .map(|b| {
            let ids: Vec<u8> = cfg.joints.iter().filter(|j| j.bus == b).map(|j| j.id).collect();
            FakeBus::new(&ids)
        })
        .collect();
    let mut robot = DynamixelRobot::with_ports(
        cfg.clone(),
        buses,
        None::<Box<FakeBus>>,
        [None, None],
        DriverOptions::default(),
    )
    .unwrap();
    let mut frame = SensorFrame::default();
    let mut targets = JointTargets::from_pose(&cfg.neutral_pose());
    robot.enable(true).unwrap();
    // Warm up (first use of thread-locals, lazily built statics).
    for _ in 0..5 {
        robot.write(&targets).unwrap();
        robot.read(&mut frame).unwrap();
    }
    // A gain schedule's two phases, switched every 20 cycles (write_gains on a change).
    let configured = marta_runtime::gains::PositionGains::configured(&cfg);
    let stiff = marta_runtime::gains::PositionGains {
        p: configured.p.map(|p| if p == 0 { 0 } else { 200 }),
        d: configured.p.map(|p| if p == 0 { 0 } else { 64 }),
    };
    robot.write_gains(&stiff).unwrap();
    ALLOCATIONS.store(0, Ordering::SeqCst);
    COUNTING.store(true, Ordering::SeqCst);
    for k in 0..200 {
        targets.position_rad[3] = 0.001 * (k % 50) as f32;
        if k % 20 == 0 {
            robot
                .write_gains(if k % 40 == 0 { &configured } else { &stiff })
                .unwrap();
        }
        robot.write(&targets).unwrap();
        robot.read(&mut frame).unwrap();
    }
    COUNTING.store(false, Ordering::SeqCst);
    assert_eq!(
        ALLOCATIONS.load(Ordering::SeqCst),
        0,
        "allocations during 200 cycles with 10 gain writes"
    );
    // The cycles did run: every servo fresh, the goal written came back.
    assert!(
        frame.joints.status.iter().all(|s| !s.stale),
        "{:?}",
        frame.joints.status
    );
    let want = (0.001f64 * 49.0).clamp(cfg.joints[3].min_rad, cfg.joints[3].max_rad);
    assert!(
        (f64::from(frame.joints.position_rad[3]) - want).abs() < 0.002,
        "{}",
        frame.joints.position_rad[3]
    );
}
