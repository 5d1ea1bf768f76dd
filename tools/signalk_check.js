#!/usr/bin/env node
// Reads compassd's NMEA 0183 from a TCP port with Signal K's own parser (@signalk/nmea0183-signalk, the one
// signalk-server's NMEA 0183 connections use) and checks every sentence becomes the Signal K paths a user
// expects: HDG -> navigation.headingMagnetic (+ navigation.magneticVariation), HDT -> navigation.headingTrue;
// THS -> navigation.headingTrue or nothing (versions up to 3.20.1 have no THS hook); $PTNTHTM (compassd's
// attitude for gpsd) -> nothing (no hook: ignored, nothing misread) or, should a version read it, its true
// heading as navigation.headingTrue and pitch/roll as navigation.attitude.
//
//   npm install --prefix /tmp/sk @signalk/nmea0183-signalk
//   NODE_PATH=/tmp/sk/node_modules node tools/signalk_check.js 127.0.0.1 10110 [lines]
//
// Exit 0 when every line parsed into those paths with angles in radians that match the sentence; 1 otherwise.
const net = require('net')
const Parser = require('@signalk/nmea0183-signalk')

const [host = '127.0.0.1', port = '10110', want = '50'] = process.argv.slice(2)
const parser = new Parser()
let seen = 0
let bad = 0
const paths = new Set()
const ignored = {}
const socket = net.connect(Number(port), host)
let buffer = ''
socket.on('data', (chunk) => {
  buffer += chunk.toString('ascii')
  let nl
  while ((nl = buffer.indexOf('\n')) >= 0) {
    const line = buffer.slice(0, nl).trim()
    buffer = buffer.slice(nl + 1)
    if (!line) continue
    check(line)
    if (seen >= Number(want)) finish()
  }
})
socket.on('error', (e) => { console.error(`cannot read ${host}:${port}: ${e.message}`); process.exit(1) })

function check (line) {
  seen++
  let delta
  try { delta = parser.parse(line) } catch (e) { bad++; console.error(`refused: ${line}: ${e.message}`); return }
  const fields = line.split('*')[0].split(',')
  // Sentences Signal K may leave alone: nothing read is nothing misread.
  const mayIgnore = fields[0] === '$PTNTHTM' || fields[0].endsWith('THS')
  if (!delta) {
    if (mayIgnore) { ignored[fields[0]] = (ignored[fields[0]] || 0) + 1; return }
    bad++; console.error(`ignored: ${line}`); return
  }
  const values = delta.updates.flatMap((u) => u.values)
  const rad = (deg) => Number(deg) * Math.PI / 180
  const near = (path, deg) => values.some((v) => v.path === path && Math.abs(v.value - rad(deg)) < 1e-6)
  let ok
  if (fields[0].endsWith('HDG')) {
    const variation = fields[5] === 'W' ? -Number(fields[4]) : Number(fields[4])
    ok = near('navigation.headingMagnetic', fields[1]) &&
      (fields[4] === '' || near('navigation.magneticVariation', variation))
  } else if (fields[0].endsWith('HDT') || fields[0].endsWith('THS')) {
    ok = near('navigation.headingTrue', fields[1])
  } else if (fields[0] === '$PTNTHTM') {
    const att = values.find((v) => v.path === 'navigation.attitude')
    ok = values.every((v) => v.path === 'navigation.headingTrue' || v.path === 'navigation.attitude') &&
      (!values.some((v) => v.path === 'navigation.headingTrue') || near('navigation.headingTrue', fields[1])) &&
      (!att || (Math.abs(att.value.pitch - rad(fields[3])) < 1e-6 && Math.abs(att.value.roll - rad(fields[5])) < 1e-6))
  } else {
    ok = false
  }
  values.forEach((v) => paths.add(v.path))
  if (!ok) { bad++; console.error(`wrong values: ${line} -> ${JSON.stringify(values)}`) }
}

function finish () {
  const left = Object.entries(ignored).map(([k, n]) => `${k} ${n}`).join(', ') || 'none'
  console.log(`${seen} sentences, ${bad} refused or wrong; Signal K paths: ${[...paths].sort().join(', ')}; ignored (no hook): ${left}`)
  process.exit(bad === 0 ? 0 : 1)
}
